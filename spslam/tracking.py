"""Per-frame camera tracking: optimise one pose against the frozen scene field.

The pose is a 7-vector (tx, ty, tz, qx, qy, qz, qw) (see :mod:`spslam.geometry`), optimised with
Adam, separate learning rates for the quaternion and the translation, on ``Mt`` random pixels
with valid depth (with ``tracking.observed_only``, only those whose point, at the start pose,
lies on the part of the map earlier frames observed): one batch per frame by default, a new
batch every iteration with ``tracking.resample`` (the paper). The pose of minimum loss over
the iterations is kept (the loss at iteration i is that of the pose before step i, so the
initial pose is a candidate too; the last iteration takes no backward pass or step, whose pose
would never be a candidate). Only the pose receives gradients: the map is frozen, so on the
CPU the rays are rendered and scored by one fused C kernel (``render.fused``,
:func:`spslam.native.render_loss`) that also gives their gradient.
"""

from __future__ import annotations

import contextlib
import math
import time
from dataclasses import dataclass

import torch
from torch import Tensor

from spslam import native
from spslam.config import Config
from spslam.geometry import matrix_to_pose7, pixel_rays, pose7_to_matrix
from spslam.losses import ray_losses, total_loss
from spslam.raygroups import grouped_backward
from spslam.render import ray_samples, render_rays
from spslam.timing import NULL_TIMERS, Timers


@dataclass
class TrackResult:
    """Outcome of tracking one frame."""

    pose: Tensor
    """(7,) the pose of minimum loss."""
    loss: float
    """Its loss."""
    losses: list[float]
    """Loss at every iteration."""


def constant_velocity(prev2: Tensor, prev1: Tensor) -> Tensor:
    """Constant-velocity prediction ``T_k = T_{k-1} T_{k-2}^{-1} T_{k-1}`` of 7-vector poses."""
    a, b = pose7_to_matrix(prev2), pose7_to_matrix(prev1)
    return matrix_to_pose7(b @ torch.linalg.inv(a) @ b)


def trust_region(start: Tensor, pose: Tensor, metres: float, degrees: float) -> Tensor:
    """``pose`` (7,) moved back towards ``start`` along the straight path between them (lerp of
    the translation, normalised lerp of the quaternion) until it is at most ``metres`` and
    ``degrees`` away; ``pose`` itself where it already is."""
    a, b = pose7_to_matrix(start.detach().double()), pose7_to_matrix(pose.detach().double())
    dist = float((a[:3, 3] - b[:3, 3]).norm())
    cos = float((((a[:3, :3].T @ b[:3, :3]).trace() - 1.0) / 2.0).clamp(-1.0, 1.0))
    angle = math.degrees(math.acos(cos))
    f = min(1.0, metres / max(dist, 1e-12), degrees / max(angle, 1e-12))
    if f >= 1.0:
        return pose
    q0, q1 = start[3:], pose[3:]
    q1 = -q1 if float((q0 * q1).sum()) < 0 else q1
    q = q0 + f * (q1 - q0)
    return torch.cat([start[:3] + f * (pose[:3] - start[:3]), q / q.norm()])


class PixelSampler:
    """Draws random pixels among those with valid depth of one frame (precomputed once)."""

    def __init__(self, depth: Tensor, min_depth: float, max_depth: float):
        if depth.ndim != 2:
            raise ValueError(f"depth must be (H, W), got {tuple(depth.shape)}")
        valid = torch.isfinite(depth) & (depth > min_depth) & (depth <= max_depth)
        self.flat = torch.nonzero(valid.reshape(-1)).squeeze(1)
        self.width = depth.shape[1]

    def __len__(self) -> int:
        return int(self.flat.numel())

    def sample(self, n: int, gen: torch.Generator) -> Tensor:
        """(n, 2) int64 pixel coordinates (u, v), uniformly with replacement."""
        pick = torch.randint(0, len(self), (n,), generator=gen).to(self.flat.device)
        f = self.flat[pick]
        return torch.stack([f % self.width, f // self.width], dim=-1)


def observed_sample(volume, sampler: PixelSampler, n: int, gen: torch.Generator,
                    depth: Tensor, K: Tensor, pose: Tensor) -> Tensor:
    """(m, 2) pixels, m <= n, among ``4 n`` drawn by ``sampler``: those whose depth point, with
    ``pose`` (7,), lies in a voxel earlier frames observed (:meth:`SparseVolume.encoded`),
    the first n of them in draw order; the first n drawn where fewer than n / 8 are."""
    cand = sampler.sample(4 * n, gen)
    with torch.no_grad():
        origins, dirs = pixel_rays(cand.to(pose.dtype), K, pose.detach())
        d = depth[cand[:, 1], cand[:, 0]].to(dirs.dtype)
        keep = volume.encoded(origins + d[:, None] * dirs)
    idx = torch.nonzero(keep).squeeze(1)
    if idx.numel() < max(n // 8, 1):
        return cand[:n]
    return cand.index_select(0, idx[:n])


def frame_loss(field, uv: Tensor, pose: Tensor, K: Tensor, rgb: Tensor, depth: Tensor,
               cfg: Config, gen: torch.Generator | None, z: Tensor | None = None) -> Tensor:
    """Loss of rendering pixels ``uv`` of a frame from ``pose`` (one (7,) or one per pixel).

    rgb (H, W, 3) float in [0, 1] and depth (H, W) metres are the frame's images; ``z`` the
    rays' samples when drawn beforehand (:func:`spslam.render.ray_samples`), else ``gen`` draws.
    """
    u, v = uv[:, 0], uv[:, 1]
    origins, dirs = pixel_rays(uv.to(pose.dtype), K, pose)
    d_gt = depth[v, u]
    out = render_rays(field, origins, dirs, d_gt, cfg, generator=gen, z=z)
    loss, _ = total_loss(out, rgb[v, u], d_gt, cfg.loss, cfg.volume.truncation)
    return loss


def inlier_rays(field, tables: native.RenderTables | None, uv: Tensor, pose: Tensor, K: Tensor,
                rgb: Tensor, depth: Tensor, z: Tensor, cfg: Config) -> Tensor | None:
    """(N,) bool: the rays ``uv`` (samples ``z``) whose loss from ``pose`` is at most
    ``tracking.outlier_ratio`` times the median ray loss (the fused renderer's per-ray losses
    with ``tables``, else the torch code's); None when that would keep fewer than half of them or
    a loss is not finite (all are kept then)."""
    u, v = uv[:, 0], uv[:, 1]
    with torch.no_grad():
        origins, dirs = pixel_rays(uv.to(pose.dtype), K, pose.detach())
        d_gt, c_gt = depth[v, u], rgb[v, u]
        if tables is not None:
            lw = cfg.loss
            per_ray = native.ray_losses(tables, origins, dirs, z, d_gt, c_gt,
                                        cfg.volume.truncation, cfg.render.color_min_weight,
                                        (lw.rgb, lw.depth, lw.sdf, lw.free_space))
        else:
            out = render_rays(field, origins, dirs, d_gt, cfg, z=z)
            per_ray = ray_losses(out, c_gt, d_gt, cfg.loss, cfg.volume.truncation)
    if per_ray.numel() == 0 or not bool(torch.isfinite(per_ray).all()):
        return None
    keep = per_ray <= cfg.tracking.outlier_ratio * per_ray.median()
    return keep if 2 * int(keep.sum()) >= keep.numel() else None


def _inliers(it: int, field, tables: native.RenderTables | None, uv: Tensor, pose: Tensor,
             K: Tensor, rgb: Tensor, depth: Tensor, z: Tensor, cfg: Config
             ) -> tuple[Tensor, Tensor]:
    """Iteration ``it``'s rays: ``uv`` and ``z`` of the :func:`inlier_rays` where
    ``tracking.outlier_ratio`` is on and the rays are new (the first iteration, or every one with
    ``tracking.resample``), else all of them."""
    tc = cfg.tracking
    if tc.outlier_ratio <= 0 or (it > 0 and not tc.resample):
        return uv, z
    keep = inlier_rays(field, tables, uv, pose, K, rgb, depth, z, cfg)
    return (uv, z) if keep is None else (uv[keep], z[keep])


def _fused_step(tables: native.RenderTables, uv: Tensor, trans: Tensor, quat: Tensor, K: Tensor,
                rgb: Tensor, depth: Tensor, z: Tensor, cfg: Config, timers: Timers,
                backward: bool) -> Tensor:
    """:func:`frame_loss` of pixels ``uv`` with the fused renderer, its gradient written to
    ``trans.grad`` and ``quat.grad`` (unless ``backward`` is False); returns the loss, detached.
    The kernel's forward and backward parts go to ``track_forward`` and ``track_backward``
    (the latter with the autograd pass from the rays to the pose)."""
    u, v = uv[:, 0], uv[:, 1]
    lw = cfg.loss
    split: list[float] = []
    with torch.set_grad_enabled(backward):
        pose = torch.cat([trans, quat])
        origins, dirs = pixel_rays(uv.to(pose.dtype), K, pose)
        loss = native.render_loss(tables, origins, dirs, z, depth[v, u], rgb[v, u],
                                  cfg.volume.truncation, cfg.render.color_min_weight,
                                  (lw.rgb, lw.depth, lw.sdf, lw.free_space), split)
    timers.add("track_forward", split[0])
    if backward:
        t0 = time.perf_counter()
        trans.grad, quat.grad = torch.autograd.grad(loss, [trans, quat])
        timers.add("track_backward", split[1] + time.perf_counter() - t0)
    return loss.detach()


def _step(opt: torch.optim.Optimizer, trans: Tensor, damp: Tensor | None) -> None:
    """One optimiser step; with ``damp`` (3, 3) the translation moves by ``damp`` times the
    step the optimiser took."""
    if damp is None:
        opt.step()
        return
    before = trans.detach().clone()
    opt.step()
    with torch.no_grad():
        trans.copy_(before + damp @ (trans - before))


@contextlib.contextmanager
def frozen(module: torch.nn.Module):
    """Turn off ``requires_grad`` of the module's parameters inside the block (restored after),
    so backward passes compute no parameter gradients at all, not just leave them unused."""
    params = [p for p in module.parameters() if p.requires_grad]
    for p in params:
        p.requires_grad_(False)
    try:
        yield module
    finally:
        for p in params:
            p.requires_grad_(True)


def track_frame(field, rgb: Tensor, depth: Tensor, K: Tensor, init: Tensor, cfg: Config,
                gen: torch.Generator, iters: int | None = None,
                timers: Timers = NULL_TIMERS, damp: Tensor | None = None) -> TrackResult:
    """Track one frame.

    Args:
        field: the scene field (frozen here).
        rgb: (H, W, 3) float in [0, 1]; depth: (H, W) metres (0 = invalid).
        K: (3, 3); init: (7,) starting pose; gen: CPU generator for pixel and sample draws.
        iters: iterations (default ``cfg.tracking.iters``).
        timers: where the forward, backward and optimiser times go.
        damp: (3, 3) applied to every translation step (world frame; ``tracking.weak_geometry``,
            :func:`spslam.constraint.step_filter`), or None.
    """
    tc = cfg.tracking
    iters = tc.iters if iters is None else iters
    sampler = PixelSampler(depth, cfg.volume.min_depth, cfg.volume.max_depth)
    if len(sampler) == 0 or iters <= 0:
        return TrackResult(init.detach().clone(), float("nan"), [])
    trans = init[:3].detach().clone().requires_grad_(True)
    quat = init[3:].detach().clone().requires_grad_(True)
    opt = torch.optim.Adam([{"params": [quat], "lr": tc.lr_rot},
                            {"params": [trans], "lr": tc.lr_trans}])
    # the best loss and pose stay on the device (no host sync per iteration); read once at the end
    best_loss, best_pose, values = None, init.detach().clone(), []

    def draw() -> Tensor:
        if not tc.observed_only:
            return sampler.sample(tc.pixels, gen)
        return observed_sample(field.volume, sampler, tc.pixels, gen, depth, K, init)

    uv = draw()
    with frozen(field):
        tables = field.render_tables() if cfg.render.fused else None
        for it in range(iters):
            if tc.resample and it > 0:
                uv = draw()
            z = ray_samples(depth[uv[:, 1], uv[:, 0]], cfg, gen)
            uv, z = _inliers(it, field, tables, uv, init, K, rgb, depth, z, cfg)

            def loss_fn(lo: int, hi: int, uv: Tensor = uv, z: Tensor = z) -> Tensor:
                return frame_loss(field, uv[lo:hi], torch.cat([trans, quat]), K, rgb, depth, cfg,
                                  None, z=z[lo:hi])

            pose = torch.cat([trans, quat]).detach()
            last = it == iters - 1  # the pose a last step would give is never a candidate
            opt.zero_grad(set_to_none=True)
            if tables is not None:
                value = _fused_step(tables, uv, trans, quat, K, rgb, depth, z, cfg, timers,
                                    backward=not last)
            else:
                value = grouped_backward(uv.shape[0], cfg.slam.ray_groups, loss_fn,
                                         [trans, quat], timers, "track", backward=not last)
            values.append(value)
            if best_loss is None:
                best_loss = torch.full_like(value, float("inf"))
            better = value < best_loss
            best_loss = torch.where(better, value, best_loss)
            best_pose = torch.where(better, pose, best_pose)
            if not last:
                with timers.section("track_optimiser"):
                    _step(opt, trans, damp)
    q = best_pose[3:] / best_pose[3:].norm()
    best_pose = torch.cat([best_pose[:3], torch.where(q[3] < 0, -q, q)])
    losses = [float(v) for v in torch.stack(values).cpu()]
    assert best_loss is not None, "iters > 0 tracks at least once"
    return TrackResult(best_pose, float(best_loss), losses)
