"""The four training losses of SP-SLAM and their weighted sum.

Conventions (see :mod:`spslam.render`): ``t`` is the normalised TSDF in [-1, 1] (metric SDF =
``t * tr``, positive in front of the surface), ``z`` the sample depths, ``D`` the observed depth.

- ``L_rgb = mean over rays and channels of (C_hat - C)^2``;
- ``L_depth = mean over rays of (D_hat - D)^2``;
- ``L_sdf``: samples with ``|z - D| < tr``; per ray the mean of ``(t * tr - (D - z))^2`` (the
  paper's equation with metric s = t * tr), then the mean over all rays;
- ``L_fs``: samples with ``z < D - tr``; per ray the mean of ``(t - 1)^2`` (the paper's
  ``(s - tr)^2`` in units of tr), then the mean over all rays.

A ray without samples in a region contributes 0 to that term and still counts in the mean over
rays (the 1/|M| of the paper's equations).
"""

from __future__ import annotations

from torch import Tensor

from .config import LossConfig

__all__ = ["rgb_loss", "depth_loss", "sdf_loss", "free_space_loss", "total_loss", "ray_losses"]


def _check_rays(tsdf: Tensor, z: Tensor, depth: Tensor) -> None:
    if tsdf.ndim != 2 or z.shape != tsdf.shape or depth.shape != tsdf.shape[:1]:
        raise ValueError(f"expected tsdf (N, S), z (N, S), depth (N,); got {tuple(tsdf.shape)}, "
                         f"{tuple(z.shape)}, {tuple(depth.shape)}")


def _per_ray(err: Tensor, mask: Tensor) -> Tensor:
    m = mask.to(err.dtype)
    return (err * m).sum(dim=1) / m.sum(dim=1).clamp_min(1)


def rgb_loss(rgb: Tensor, rgb_gt: Tensor) -> Tensor:
    """Mean squared error of rendered (N, 3) vs observed (N, 3) colours."""
    if rgb.shape != rgb_gt.shape or rgb.ndim != 2:
        raise ValueError(f"rgb shapes differ or are not (N, 3): {tuple(rgb.shape)}, "
                         f"{tuple(rgb_gt.shape)}")
    return ((rgb - rgb_gt.to(rgb)) ** 2).mean() if rgb.numel() else rgb.new_zeros(())


def depth_loss(depth: Tensor, depth_gt: Tensor) -> Tensor:
    """Mean squared error of rendered (N,) vs observed (N,) depths."""
    if depth.shape != depth_gt.shape or depth.ndim != 1:
        raise ValueError(f"depth shapes differ or are not (N,): {tuple(depth.shape)}, "
                         f"{tuple(depth_gt.shape)}")
    return ((depth - depth_gt.to(depth)) ** 2).mean() if depth.numel() else depth.new_zeros(())


def _sdf_per_ray(tsdf: Tensor, z: Tensor, depth: Tensor, tr: float) -> Tensor:
    _check_rays(tsdf, z, depth)
    d = depth.to(tsdf)[:, None]
    z = z.to(tsdf)
    return _per_ray((tsdf * tr - (d - z)) ** 2, (z - d).abs() < tr)


def _fs_per_ray(tsdf: Tensor, z: Tensor, depth: Tensor, tr: float) -> Tensor:
    _check_rays(tsdf, z, depth)
    return _per_ray((tsdf - 1) ** 2, z.to(tsdf) < depth.to(tsdf)[:, None] - tr)


def _mean(per_ray: Tensor) -> Tensor:
    return per_ray.mean() if per_ray.numel() else per_ray.new_zeros(())


def sdf_loss(tsdf: Tensor, z: Tensor, depth: Tensor, tr: float) -> Tensor:
    """Near-surface SDF loss: samples with |z - D| < tr, per-ray mean of (t tr - (D - z))^2."""
    return _mean(_sdf_per_ray(tsdf, z, depth, tr))


def free_space_loss(tsdf: Tensor, z: Tensor, depth: Tensor, tr: float) -> Tensor:
    """Free-space loss: samples with z < D - tr, per-ray mean of (t - 1)^2."""
    return _mean(_fs_per_ray(tsdf, z, depth, tr))


def total_loss(render_out: dict[str, Tensor], rgb_gt: Tensor, depth_gt: Tensor,
               cfg: LossConfig, truncation: float) -> tuple[Tensor, dict[str, Tensor]]:
    """Weighted sum ``l_rgb L_rgb + l_depth L_depth + l_sdf L_sdf + l_fs L_fs``.

    Args:
        render_out: :func:`spslam.render.render_rays` output (rgb, depth, tsdf, z).
        rgb_gt: (N, 3) in [0, 1]; depth_gt: (N,) metres.
        cfg: the loss weights; truncation: tr in metres.
    Returns:
        total (scalar), and the unweighted terms {'rgb', 'depth', 'sdf', 'fs'} (scalars, still
        attached to the graph).
    """
    terms = {
        "rgb": rgb_loss(render_out["rgb"], rgb_gt),
        "depth": depth_loss(render_out["depth"], depth_gt),
        "sdf": sdf_loss(render_out["tsdf"], render_out["z"], depth_gt, truncation),
        "fs": free_space_loss(render_out["tsdf"], render_out["z"], depth_gt, truncation),
    }
    total = (cfg.rgb * terms["rgb"] + cfg.depth * terms["depth"] + cfg.sdf * terms["sdf"]
             + cfg.free_space * terms["fs"])
    return total, terms


def ray_losses(render_out: dict[str, Tensor], rgb_gt: Tensor, depth_gt: Tensor, cfg: LossConfig,
               truncation: float) -> Tensor:
    """Each ray's share of :func:`total_loss` (N,): its weighted colour (mean over the three
    channels), depth, SDF and free-space terms; their mean over the rays is the total loss (to
    float rounding)."""
    tsdf, z = render_out["tsdf"], render_out["z"]
    rgb = ((render_out["rgb"] - rgb_gt.to(render_out["rgb"])) ** 2).mean(dim=1)
    dep = (render_out["depth"] - depth_gt.to(render_out["depth"])) ** 2
    sdf = _sdf_per_ray(tsdf, z, depth_gt, truncation)
    fs = _fs_per_ray(tsdf, z, depth_gt, truncation)
    return cfg.rgb * rgb + cfg.depth * dep + cfg.sdf * sdf + cfg.free_space * fs
