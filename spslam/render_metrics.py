"""Rendering metrics of a scene field on a view: depth L1 and colour PSNR against the input frame.

Conventions: the pose is camera-to-world (4, 4) in the OpenCV camera frame; depth is camera
z-depth in metres with 0 (or a non-finite value) meaning no reading; colour is compared in [0, 1].
Rays are rendered with :func:`spslam.render.render_rays` guided by the observed depth, with
deterministic bin-midpoint samples (no generator), so the same field and view give the same
numbers on every run.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from .config import Config
from .geometry import pixel_rays
from .render import render_rays

__all__ = ["render_frame_metrics", "psnr"]


def psnr(mse: float) -> float:
    """PSNR in dB of a mean squared error of signals in [0, 1] (``inf`` for 0)."""
    return math.inf if mse <= 0 else -10.0 * math.log10(mse)


def _field_dtype(field) -> tuple[torch.dtype, torch.device]:
    """The dtype and device of the field's parameters (float64 on the CPU for a parameter-free
    field): rays are built in them."""
    p = next(iter(field.parameters()), None) if hasattr(field, "parameters") else None
    return (torch.float64, torch.device("cpu")) if p is None else (p.dtype, p.device)


def _inputs(rgb, depth, K, pose) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Float64 tensors: rgb (H, W, 3) in [0, 1], depth (H, W), K (3, 3), pose (4, 4)."""
    rgb = torch.as_tensor(np.array(rgb))  # a copy: the input is never aliased
    depth = torch.as_tensor(np.array(depth, dtype=np.float64))
    if depth.ndim != 2:
        raise ValueError(f"depth must have shape (H, W), got {tuple(depth.shape)}")
    if rgb.shape != (*depth.shape, 3):
        raise ValueError(f"rgb must have shape {(*depth.shape, 3)}, got {tuple(rgb.shape)}")
    rgb = rgb.to(torch.float64) / 255.0 if rgb.dtype == torch.uint8 else rgb.to(torch.float64)
    K = torch.as_tensor(np.asarray(K, dtype=np.float64))
    pose = torch.as_tensor(np.asarray(pose, dtype=np.float64))
    if K.shape != (3, 3) or pose.shape != (4, 4):
        raise ValueError(f"K must be (3, 3) and pose (4, 4), got {tuple(K.shape)}, "
                         f"{tuple(pose.shape)}")
    if not (torch.isfinite(K).all() and torch.isfinite(pose).all()):
        raise ValueError("K and pose must be finite")
    return rgb, depth, K, pose


def render_frame_metrics(field, rgb, depth, K, pose, cfg: Config, stride: int = 4,
                         chunk: int = 4096, images: bool = False) -> dict:
    """Depth L1 and colour PSNR of ``field`` rendered from ``pose`` against one frame.

    Every ``stride``-th pixel per axis (rows and columns ``0, stride, ...``) with a valid depth
    (finite, > 0) is rendered in chunks of ``chunk`` rays under ``torch.no_grad()``; pixels
    without depth are ignored.

    Args:
        field: anything with ``geometry(points (N, 3)) -> (tsdf (N,), valid (N,))`` and
            ``color(points (N, 3)) -> (N, 3)``, e.g. :class:`spslam.field.SceneField`.
        rgb: (H, W, 3) observed colour, uint8 in [0, 255] or float in [0, 1].
        depth: (H, W) observed z-depth, metres; 0 = no reading.
        K: (3, 3) intrinsics; pose: (4, 4) camera-to-world, OpenCV camera frame.
        cfg: the config (render sample counts, truncation).
        stride: pixel subsampling per axis (>= 1).
        images: also return the rendered pixels as images of the subsampled grid.
    Returns:
        ``{"depth_l1_cm", "psnr_db", "pixels"}``: mean |rendered - observed| depth in cm, the
        PSNR of the colour MSE over the rendered pixels and channels, and the pixel count;
        the two metrics are None when no pixel has depth. With ``images``, also
        ``"rgb_image"`` (h, w, 3) in [0, 1] and ``"depth_image"`` (h, w) metres, h = ceil(H /
        stride), w = ceil(W / stride), NaN where no pixel was rendered (no observed depth).
    """
    if int(stride) < 1 or int(chunk) < 1:
        raise ValueError(f"stride and chunk must be >= 1, got {stride}, {chunk}")
    rgb, depth, K, pose = _inputs(rgb, depth, K, pose)
    sub = torch.zeros_like(depth, dtype=torch.bool)
    sub[::stride, ::stride] = True
    vs, us = torch.nonzero(sub & torch.isfinite(depth) & (depth > 0), as_tuple=True)
    grid = sub[:, 0].sum().item(), sub[0].sum().item()
    pics = {"rgb_image": np.full((*grid, 3), np.nan), "depth_image": np.full(grid, np.nan)} if images else {}
    if len(vs) == 0:
        return {"depth_l1_cm": None, "psnr_db": None, "pixels": 0, **pics}
    dtype, device = _field_dtype(field)
    abs_sum, sq_sum = 0.0, 0.0
    with torch.no_grad():
        for a in range(0, len(vs), int(chunk)):
            v, u = vs[a:a + chunk], us[a:a + chunk]
            uv = torch.stack([u, v], 1).to(device, dtype)
            origins, dirs = pixel_rays(uv, K.to(device, dtype), pose.to(device, dtype))
            out = render_rays(field, origins, dirs, depth[v, u].to(device, dtype), cfg)
            d_ren, c_ren = out["depth"].cpu().to(torch.float64), out["rgb"].cpu().to(torch.float64)
            abs_sum += float((d_ren - depth[v, u]).abs().sum())
            sq_sum += float(((c_ren - rgb[v, u]) ** 2).sum())
            if images:
                at = (v // stride).numpy(), (u // stride).numpy()
                pics["depth_image"][at], pics["rgb_image"][at] = d_ren.numpy(), c_ren.numpy()
    n = len(vs)
    return {"depth_l1_cm": 100.0 * abs_sum / n, "psnr_db": psnr(sq_sum / (3 * n)), "pixels": n, **pics}
