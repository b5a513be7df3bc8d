"""How well a depth frame's geometry constrains the camera's translation.

A point-to-plane residual moves with the translation only along the surface normal: a frame
whose surfaces are two walls (or a floor and a wall) says nothing about motion along the line
where they meet, a single plane nothing about motion within it. The measure is the scatter of the
frame's unit normals, ``S = mean(n n^T)`` (3 x 3, trace 1): its eigenvectors are directions of
translation, its eigenvalues the share of the normals' energy along each (1/3 each for a box
corner seen square on, ~0 along a direction no surface faces). The smallest eigenvalue is the
frame's ``geometry`` health measure (:mod:`spslam.health`); ``tracking.weak_geometry`` damps the
tracker's translation steps along the weak directions (:func:`step_filter`), where only the
colour term and the constant-velocity start know where the camera went.
"""

from __future__ import annotations

import torch
from torch import Tensor

from spslam.geometry import depth_to_camera_points, normals_from_depth

__all__ = ["COLUMNS", "normal_scatter", "smallest_share", "step_filter", "step_filters"]


COLUMNS = 80
"""The scatter's default grid: about this many strided columns (every 8th pixel at 640 wide)."""


def normal_scatter(depth: Tensor, K: Tensor, min_depth: float, max_depth: float,
                   radius_px: int = 2, stride: int | None = None) -> Tensor | None:
    """``mean(n n^T)`` (3, 3) float64 of the camera-frame unit normals of every ``stride``-th
    pixel per axis (default: ``W / COLUMNS``, at least 1; finite differences over ``radius_px``
    strided pixels; valid depth in (min_depth, max_depth]); None when no pixel has a normal.
    At 640x480 the defaults' 16-pixel differences keep Kinect-like depth noise out of the
    smallest eigenvalue: on a two-wall view it stays under 0.005 with noise (0.014 with 8-pixel
    differences), 0.0002 without; the grid scales with the image, so a small image is measured
    over the same fraction of its width.

    Args:
        depth: (H, W) metres; K: (3, 3).
    """
    if stride is None:
        stride = max(1, round(depth.shape[1] / COLUMNS))
    pts, valid = depth_to_camera_points(depth.float(), K.to(depth.device).float(), min_depth,
                                        max_depth, stride=stride)
    nrm = normals_from_depth(pts, radius_px, valid)
    n = nrm[nrm.abs().sum(-1) > 0].double()
    if n.shape[0] == 0:
        return None
    return n.T @ n / n.shape[0]


def smallest_share(scatter: Tensor | None) -> float:
    """The smallest eigenvalue of a normal scatter (0 .. 1/3); NaN without one."""
    if scatter is None:
        return float("nan")
    return float(torch.linalg.eigvalsh(scatter)[0].clamp_min(0.0))


def step_filter(scatter: Tensor | None, R: Tensor, threshold: float) -> Tensor | None:
    """The (3, 3) matrix that damps a world-frame translation step along the frame's weak
    directions: ``E diag(min(1, lambda / threshold)) E^T`` with ``S = E diag(lambda) E^T`` the
    camera-frame ``scatter`` rotated to the world by ``R`` (3, 3, camera-to-world). None (no
    damping) without a scatter, with ``threshold <= 0`` or when every eigenvalue reaches it."""
    if scatter is None or threshold <= 0:
        return None
    M = step_filters(scatter[None], R[None], threshold)
    return None if M is None else M[0]


def step_filters(scatters: Tensor, R: Tensor, threshold: float) -> Tensor | None:
    """:func:`step_filter` of F frames at once: (F, 3, 3) scatters (a frame with a non-finite
    one is not damped: identity) and rotations; (F, 3, 3), or None when no frame is damped."""
    if threshold <= 0 or scatters.shape[0] == 0:
        return None
    S = scatters.double()
    finite = torch.isfinite(S).flatten(1).all(dim=1)
    S = torch.where(finite[:, None, None], S, torch.eye(3, dtype=S.dtype) / 3)
    lam, E = torch.linalg.eigh(S)
    keep = (lam.clamp_min(0.0) / threshold).clamp_max(1.0)
    keep = torch.where(finite[:, None], keep, torch.ones_like(keep))
    if bool((keep >= 1.0).all()):
        return None
    Ew = R.to(E) @ E
    return Ew @ torch.diag_embed(keep) @ Ew.transpose(1, 2)
