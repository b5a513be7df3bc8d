"""A geometric tracking start: frame-to-frame RGB-D odometry (open3d's hybrid term).

Tracking starts a frame from the constant-velocity prediction, or from the previous pose where
there is none (frame 1). Both can be far from the truth: frame 1 moves a whole frame's motion
from its start, and a fast turn breaks the velocity prediction. :func:`rgbd_odometry` estimates
the motion between the previous frame with depth and this one from the images alone (photometric
and point-to-plane terms, coarse to fine; Park et al. 2017, open3d's
``compute_rgbd_odometry``); the neural tracker then refines that start (``tracking.odometry``,
``tracking.recover_ratio`` in :mod:`spslam.config`).

open3d runs on the CPU: the images go to the host for it, whatever the SLAM device.
"""

from __future__ import annotations

import numpy as np
from torch import Tensor

__all__ = ["OdometryUnavailable", "require_open3d", "rgbd_odometry"]


class OdometryUnavailable(RuntimeError):
    """open3d cannot be imported, and the config asks for odometry."""


def require_open3d():
    """The open3d module; :class:`OdometryUnavailable` (one line) when it cannot be imported."""
    try:
        import open3d as o3d
    except ImportError:
        raise OdometryUnavailable(
            "tracking.odometry / recover_ratio / weak_geometry_odometry need open3d, which "
            "cannot be imported: install it, or set tracking.odometry=none, "
            "tracking.recover_ratio=0 and tracking.weak_geometry_odometry=false") from None
    return o3d


def _rgbd(o3d, rgb: Tensor, depth: Tensor, max_depth: float):
    color = o3d.geometry.Image(np.ascontiguousarray(rgb.detach().cpu().numpy().astype(np.uint8)))
    d = depth.detach().cpu().numpy().astype(np.float32)
    d = np.where(np.isfinite(d), d, 0.0).astype(np.float32)
    return o3d.geometry.RGBDImage.create_from_color_and_depth(
        color, o3d.geometry.Image(np.ascontiguousarray(d)), depth_scale=1.0,
        depth_trunc=float(max_depth), convert_rgb_to_intensity=True)


def _down(img: Tensor, s: int) -> Tensor:
    """Every s-th pixel per axis of an (H, W) or (H, W, 3) image (depth is not averaged across
    edges or invalid pixels; open3d smooths its own pyramid)."""
    return img[::s, ::s]


def rgbd_odometry(prev_rgb: Tensor, prev_depth: Tensor, rgb: Tensor, depth: Tensor, K: Tensor,
                  init: np.ndarray | None = None, min_depth: float = 0.1,
                  max_depth: float = 10.0, depth_diff_max: float = 0.07,
                  iters: tuple[int, ...] = (20, 10, 5), scale: int = 1) -> np.ndarray | None:
    """The motion from the current frame's camera to the previous frame's, or None on failure.

    Args:
        prev_rgb, rgb: (H, W, 3) uint8; prev_depth, depth: (H, W) metres (0 or non-finite =
            invalid); K: (3, 3) intrinsics.
        init: (4, 4) starting guess of the same motion (identity when None).
        depth_diff_max: metres between associated depths for a pixel pair to count.
        iters: Gauss-Newton iterations per pyramid level, coarse to fine.
        scale: run on every scale-th pixel per axis (the intrinsics scaled to match): about
            scale^2 times cheaper.

    Returns:
        (4, 4) float64 ``T_prev_from_cur`` (values rounded to float32): the current
        camera-to-world pose is ``pose_prev @ T``. None when the estimate failed: open3d says
        so, a motion parameter is unconstrained (no matched pixels), or it is not finite.

    Raises:
        OdometryUnavailable: open3d is not installed.
    """
    o3d = require_open3d()
    k = K.detach().cpu().double().numpy()
    if scale > 1:
        prev_rgb, prev_depth, rgb, depth = (_down(x, scale) for x in (prev_rgb, prev_depth, rgb,
                                                                      depth))
        k = k.copy()
        k[:2] /= scale  # pixel (u, v) of the strided image is (scale u, scale v)
    h, w = depth.shape
    intr = o3d.camera.PinholeCameraIntrinsic(int(w), int(h), k[0, 0], k[1, 1], k[0, 2], k[1, 2])
    opt = o3d.pipelines.odometry.OdometryOption(
        iteration_number_per_pyramid_level=o3d.utility.IntVector(list(iters)),
        depth_diff_max=float(depth_diff_max), depth_min=float(min_depth),
        depth_max=float(max_depth))
    src = _rgbd(o3d, rgb, depth, max_depth)
    dst = _rgbd(o3d, prev_rgb, prev_depth, max_depth)
    guess = np.eye(4) if init is None else np.asarray(init, dtype=np.float64)
    ok, T, info = o3d.pipelines.odometry.compute_rgbd_odometry(
        src, dst, intr, guess, o3d.pipelines.odometry.RGBDOdometryJacobianFromHybridTerm(), opt)
    # open3d reports success with the initial guess when no pixel pair matched (an information
    # matrix of zeros): the six motion parameters must all be constrained
    info = np.asarray(info, dtype=np.float64)
    if not np.isfinite(info).all() or np.linalg.eigvalsh(info).min() <= 0:
        return None
    # open3d's reductions run in parallel and their sums differ between calls in the last bits
    # (about 1e-15); rounding to float32 makes repeated calls, and so a resumed run, agree
    T = np.asarray(T, dtype=np.float64).astype(np.float32).astype(np.float64)
    if not ok or not np.isfinite(T).all():
        return None
    return T
