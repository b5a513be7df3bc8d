"""Mapping: joint optimisation of the scene and the poses of the selected frames.

Rays come from the runtime pixel database (no keyframe images): each iteration draws ``Mp`` pixels
spread evenly over the selected frames (``Mp / F`` per frame, the paper's ``Mp / 200``). The voxel
embeddings, tri-planes and both decoders are optimised with their own learning rates, together with
the selected frames' poses. The first frame's pose stays fixed: it anchors the world frame.

A fresh Adam optimiser is built for every mapping step (as in the reference implementation), so
no optimiser state lives between steps.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from spslam.config import Config
from spslam.geometry import pixel_rays
from spslam.losses import total_loss
from spslam.pixeldb import PixelDB
from spslam.render import render_rays


@dataclass
class MapResult:
    """Outcome of one mapping step."""

    losses: list[float]
    """Loss at every iteration."""
    frames: int
    """Number of frames optimised."""


def _make_optimizer(field, pose_param: Tensor | None, cfg: Config) -> torch.optim.Optimizer:
    groups = field.param_groups(cfg.mapping)
    if pose_param is not None:
        groups.append({"name": "poses", "params": [pose_param], "lr": cfg.mapping.lr_pose})
    return torch.optim.Adam(groups)


def map_step(field, poses: Tensor, frame_ids: Tensor, pixeldb: PixelDB, K: Tensor, cfg: Config,
             gen: torch.Generator, iters: int | None = None, optimise_poses: bool = True
             ) -> MapResult:
    """Run ``iters`` (default ``cfg.mapping.iters``) joint iterations; updates ``poses`` in place.

    Args:
        field: the scene field (optimised).
        poses: (N, 7) all frames' poses; rows ``frame_ids`` are optimised (row 0 stays fixed).
        frame_ids: (F,) int64 selected frame ids, all present in ``pixeldb``.
        K: (3, 3) intrinsics; gen: CPU generator of pixel and sample draws.
    """
    iters = cfg.mapping.iters if iters is None else iters
    frame_ids = frame_ids.to(torch.int64).cpu()
    movable = frame_ids != 0
    pose_param = None
    if optimise_poses and bool(movable.any()):
        pose_param = poses[frame_ids[movable]].detach().clone().requires_grad_(True)
    fixed = poses[frame_ids].detach()
    opt = _make_optimizer(field, pose_param, cfg)
    per_frame = max(1, cfg.mapping.pixels // max(frame_ids.numel(), 1))
    row_of_movable = torch.cumsum(movable.long(), 0) - 1
    losses = []
    for _ in range(iters):
        fidx, uv, rgb, depth = pixeldb.sample(frame_ids, per_frame, gen)
        if fidx.numel() == 0:
            break
        fidx = fidx.cpu()
        if pose_param is None:
            ray_poses = fixed[fidx]
        else:
            sel = torch.where(movable[fidx], row_of_movable[fidx], 0)
            ray_poses = torch.where(movable[fidx, None].to(poses.device), pose_param[sel],
                                    fixed[fidx])
        origins, dirs = pixel_rays(uv.to(ray_poses.dtype), K, ray_poses)
        out = render_rays(field, origins, dirs, depth, cfg, generator=gen)
        loss, _ = total_loss(out, rgb, depth, cfg.loss, cfg.volume.truncation)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    if pose_param is not None:
        with torch.no_grad():
            q = pose_param[:, 3:] / pose_param[:, 3:].norm(dim=1, keepdim=True)
            q = torch.where(q[:, 3:] < 0, -q, q)
            poses[frame_ids[movable]] = torch.cat([pose_param[:, :3], q], dim=1).to(poses)
    return MapResult(losses, int(frame_ids.numel()))
