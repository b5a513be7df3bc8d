"""Depth-guided ray sampling, bell-shaped weights and compositing.

Rays are ``p = o + z * d`` with camera z = 1 directions (:func:`spslam.geometry.pixel_rays`), so
``z`` is camera z-depth and compares directly with the observed depth D.

**Weights** follow the reference implementations of this family (ESLAM, which SP-SLAM builds on;
Co-SLAM). With ``t`` the decoder's normalised TSDF in [-1, 1] (metric SDF = t * tr):

1. ``w_i = sigmoid(t_i / tr) * sigmoid(-t_i / tr)``: the paper's bell with ``s = t``, the
   *normalised* value, divided by tr in metres (a bell whose metric width is about tr^2);
2. weights beyond the first surface crossing are zeroed: with ``i*`` the first sample index where
   ``t_i * t_{i+1} < 0``, keep samples with ``z_i < z_{i*} + tr``; a ray without a crossing keeps
   all its samples (a sample with t exactly 0 is no strict crossing: the mask, and so the
   rendered depth, switches there, which matters only for finite-difference checks);
3. normalise per ray: ``w_i / (sum_j w_j + 1e-8)``.

Then ``C = sum w_i c_i`` and ``D = sum w_i z_i`` (the paper's rendering equation). Colour is
decoded only at samples whose weight exceeds ``render.color_min_weight``, and the skipped weight
is spread over the decoded samples (``C = sum_kept w_i c_i * sum w / sum_kept w``): free-space
samples have weights of order 1e-6 and are most of the samples. The losses
(:mod:`spslam.losses`) compare ``z + t * tr`` with D near the surface and ``t`` with 1 in front of
it, which is what gives the paper's loss weights (sdf 1000, free-space 20) their meaning.
"""

from __future__ import annotations

import torch
from torch import Tensor

from .config import Config
from .gather import sync_free

__all__ = ["sample_along_rays", "ray_samples", "bell_weights", "render_rays"]


def _stratified(lo: Tensor, hi: Tensor, n: int, generator: torch.Generator | None) -> Tensor:
    """(N, n) one sample in each of n equal bins of [lo, hi]; bin midpoints without generator."""
    if n <= 0:
        return lo.new_zeros(lo.shape[0], 0)
    if generator is None:
        u = torch.full((lo.shape[0], n), 0.5, dtype=lo.dtype, device=lo.device)
    else:
        u = torch.rand(lo.shape[0], n, generator=generator, dtype=lo.dtype,
                       device=generator.device).to(lo.device)
    k = torch.arange(n, dtype=lo.dtype, device=lo.device)
    return lo[:, None] + (hi - lo)[:, None] * (k + u) / n


def sample_along_rays(depth: Tensor, n_uniform: int = 32, n_surface: int = 11,
                      near: float = 0.2, far: float = 1.02, tr: float = 0.08,
                      generator: torch.Generator | None = None) -> Tensor:
    """Depth-guided samples along each ray.

    ``n_uniform`` stratified samples in ``[near * D, far * D]`` and ``n_surface`` stratified
    samples in ``[max(D - tr, 0), D + tr]``, merged and sorted. Without a generator each sample
    sits at its bin's midpoint (deterministic, for evaluation).

    Args:
        depth: (N,) observed depth D in metres (> 0 for meaningful rays; 0 gives samples in
            [0, tr] and zeros, without error).
        generator: torch generator of the jitter; its device draws the numbers.
    Returns:
        z (N, n_uniform + n_surface), sorted ascending along each ray.
    """
    if depth.ndim != 1:
        raise ValueError(f"depth must have shape (N,), got {tuple(depth.shape)}")
    if not depth.is_floating_point():
        raise ValueError("depth must be a floating tensor")
    zu = _stratified(near * depth, far * depth, n_uniform, generator)
    zs = _stratified((depth - tr).clamp_min(0), depth + tr, n_surface, generator)
    return torch.sort(torch.cat([zu, zs], dim=1), dim=1).values


def bell_weights(tsdf: Tensor, z: Tensor, tr: float) -> Tensor:
    """Compositing weights of normalised TSDF samples (see the module docstring).

    Args:
        tsdf: (N, S) normalised TSDF t along each ray; z: (N, S) sorted sample depths.
        tr: truncation in metres.
    Returns:
        (N, S), each row summing to 1 (up to 1e-8) unless every weight vanished.
    """
    if tsdf.ndim != 2 or tsdf.shape != z.shape:
        raise ValueError(f"tsdf and z must both be (N, S), got {tuple(tsdf.shape)}, "
                         f"{tuple(z.shape)}")
    w = torch.sigmoid(tsdf / tr) * torch.sigmoid(-tsdf / tr)
    if tsdf.shape[1] > 1:
        cross = (tsdf[:, 1:] * tsdf[:, :-1]) < 0  # (N, S-1)
        first = torch.argmax(cross.to(torch.uint8), dim=1, keepdim=True)
        z_first = torch.gather(z, 1, first)
        keep = (z < z_first + tr) | ~cross.any(dim=1, keepdim=True)
        w = w * keep.to(w.dtype)
    return w / (w.sum(dim=1, keepdim=True) + 1e-8)


def ray_samples(depth: Tensor, cfg: Config, generator: torch.Generator | None = None) -> Tensor:
    """The depth-guided samples (N, S) of rays with observed depth (N,) at the config's counts and
    interval (:func:`sample_along_rays`)."""
    r = cfg.render
    return sample_along_rays(depth.detach(), r.n_uniform, r.n_surface, r.near_factor,
                             r.far_factor, cfg.volume.truncation, generator)


def render_rays(field, origins: Tensor, dirs: Tensor, depth: Tensor, cfg: Config,
                generator: torch.Generator | None = None, z: Tensor | None = None
                ) -> dict[str, Tensor]:
    """Render colour and depth of rays guided by their observed depth.

    Args:
        field: a :class:`spslam.field.SceneField` (``field(points) -> (tsdf, rgb, valid)``).
        origins, dirs: (N, 3) rays (camera z = 1 directions).
        depth: (N,) observed depth D.
        cfg: the config (``cfg.render`` sample counts and interval, ``cfg.volume.truncation``).
        generator: jitter of the stratified samples; None for bin midpoints.
        z: (N, S) sample depths drawn beforehand (:func:`ray_samples`); then no draw here.
    Returns:
        dict with rgb (N, 3), depth (N,), tsdf (N, S), z (N, S), weights (N, S), valid (N, S).
    """
    if origins.ndim != 2 or origins.shape[-1] != 3 or dirs.shape != origins.shape:
        raise ValueError(f"origins and dirs must both be (N, 3), got {tuple(origins.shape)}, "
                         f"{tuple(dirs.shape)}")
    if depth.shape != origins.shape[:1]:
        raise ValueError(f"depth must have shape ({origins.shape[0]},), got {tuple(depth.shape)}")
    r, tr = cfg.render, cfg.volume.truncation
    z = (ray_samples(depth, cfg, generator) if z is None else z).to(dirs.dtype)
    pts = origins[:, None, :] + z[..., None] * dirs[:, None, :]
    n, s = z.shape
    tsdf, valid = field.geometry(pts.reshape(-1, 3))
    tsdf, valid = tsdf.reshape(n, s), valid.reshape(n, s)
    w = bell_weights(tsdf, z.to(tsdf.dtype), tr)
    mask = w > r.color_min_weight
    if sync_free(w):  # every sample's colour (masked below): no host sync for the compaction
        rgb = field.color(pts.reshape(-1, 3)).to(w.dtype)
    else:
        need = torch.nonzero(mask.reshape(-1)).squeeze(1)
        rgb = torch.zeros(n * s, 3, dtype=w.dtype, device=w.device)
        rgb = rgb.index_put((need,), field.color(pts.reshape(-1, 3).index_select(0, need)))
    w_c = w * mask.to(w.dtype)
    scale = w.sum(dim=1) / (w_c.sum(dim=1) + 1e-12)
    return {
        "rgb": (w_c[..., None] * rgb.reshape(n, s, 3)).sum(dim=1) * scale[:, None],
        "depth": (w * z.to(w.dtype)).sum(dim=1),
        "tsdf": tsdf,
        "z": z,
        "weights": w,
        "valid": valid,
    }
