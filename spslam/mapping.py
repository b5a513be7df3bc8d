"""Mapping: joint optimisation of the scene and the poses of the selected frames.

Rays come from the runtime pixel database (no keyframe images): each iteration draws ``Mp`` pixels
spread evenly over the selected frames (``Mp / F`` per frame, the paper's ``Mp / 200``). The voxel
embeddings, tri-planes and both decoders are optimised with their own learning rates, together with
the selected frames' poses. The first frame's pose stays fixed: it anchors the world frame.

A fresh Adam optimiser is built for every mapping step (as in the reference implementation), so
no optimiser state lives between steps.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable

import torch
from torch import Tensor

from spslam import native
from spslam.config import Config, LearningRates
from spslam.field import mlp_linears
from spslam.geometry import pixel_rays
from spslam.losses import total_loss
from spslam.pixeldb import PixelDB
from spslam.raygroups import grouped_backward
from spslam.render import ray_samples, render_rays
from spslam.timing import NULL_TIMERS, Timers


@dataclass
class MapResult:
    """Outcome of one mapping step."""

    losses: list[float]
    """Loss at every iteration."""
    frames: int
    """Number of frames optimised."""


class JointOptimisation:
    """The joint optimisation of the scene field and the poses of a fixed set of frames, with one
    Adam optimiser that lives as long as this object (mapping builds one per mapping step; the
    refinement keeps one for all its iterations and checkpoints it with :meth:`state_dict`).

    Every :meth:`iteration` draws ``pixels / F`` stored pixels of each of the F frames, so the
    rays are stratified over the frames and none is left out. Frame 0's pose never moves (it
    anchors the world frame) unless ``anchor_first`` is False.

    Args:
        field: the scene field (optimised).
        poses: (N, 7) all frames' poses; rows ``frame_ids`` are the starting poses.
        frame_ids: (F,) int64 frame ids, all present in ``pixeldb``.
        K: (3, 3) intrinsics; cfg: the config (render, loss, volume.truncation).
        pixels: rays per iteration; lr: the learning rates (``mapping.lr``, ``refine.lr``).
        optimise_poses: False keeps the poses fixed and optimises the field only.
        anchor_first: keep frame 0's pose fixed.
        damp: (F, 3, 3) filters of each frame's translation steps (``mapping.weak_geometry``,
            :func:`spslam.constraint.step_filter`), or None.
        step_scale: (F,) factors of each frame's pose steps (``mapping.pose_settle``), or None.
    """

    def __init__(self, field, poses: Tensor, frame_ids: Tensor, pixeldb: PixelDB, K: Tensor,
                 cfg: Config, pixels: int, lr: LearningRates, optimise_poses: bool = True,
                 anchor_first: bool = True, damp: Tensor | None = None,
                 step_scale: Tensor | None = None):
        self.field, self.pixeldb, self.K, self.cfg = field, pixeldb, K, cfg
        self.frame_ids = frame_ids.to(torch.int64).cpu()
        self.movable = (self.frame_ids != 0) | (not anchor_first)
        self.pose_param = None
        if optimise_poses and bool(self.movable.any()):
            self.pose_param = poses[self.frame_ids[self.movable]].detach().clone()
            self.pose_param.requires_grad_(True)
        self.fixed = poses[self.frame_ids].detach()
        self.damp = None if damp is None or self.pose_param is None else \
            damp[self.movable.to(damp.device)].to(self.pose_param)
        self.step_scale = None if step_scale is None or self.pose_param is None else \
            step_scale[self.movable.to(step_scale.device)].to(self.pose_param)[:, None]
        groups = field.param_groups(lr)
        if self.pose_param is not None:
            groups.append({"name": "poses", "params": [self.pose_param], "lr": lr.pose})
        # fused: one kernel per step instead of a dozen passes over ~10M parameters (measured on
        # 2 CPU cores with a 300-frame map: 35 ms -> 7 ms per step); CPU and CUDA both have it
        self.optimizer = torch.optim.Adam(groups, fused=True)
        self.per_frame = max(1, int(pixels) // max(self.frame_ids.numel(), 1))
        self.row_of_movable = torch.cumsum(self.movable.long(), 0) - 1
        # the same on the poses' device, so that a ray's pose is found without a host sync
        self._movable_dev = self.movable.to(self.fixed.device)
        self._row_dev = self.row_of_movable.to(self.fixed.device)

    def _ray_poses(self, fidx: Tensor) -> Tensor:
        if self.pose_param is None:
            return self.fixed[fidx]
        sel = torch.where(self._movable_dev[fidx], self._row_dev[fidx], 0)
        return torch.where(self._movable_dev[fidx, None], self.pose_param[sel], self.fixed[fidx])

    def iteration(self, gen: torch.Generator, timers: Timers = NULL_TIMERS) -> Tensor | None:
        """One optimiser step on freshly drawn rays; its loss (a detached scalar on the device:
        reading it is the caller's host sync), or None when no frame has pixels. The forward,
        backward and optimiser times go to ``timers``."""
        with timers.section("map_sample"):
            fidx, uv, rgb, depth = self.pixeldb.sample(self.frame_ids, self.per_frame, gen)
            if fidx.numel() == 0:
                return None
            z = ray_samples(depth, self.cfg, gen)

        self.optimizer.zero_grad(set_to_none=True)
        params = [p for g in self.optimizer.param_groups for p in g["params"] if p.requires_grad]
        tables = self.field.render_tables() if self.cfg.render.fused_mapping else None
        if tables is not None:
            loss = self._fused_backward(tables, fidx, uv, rgb, depth, z, params, timers)
        else:
            loss = grouped_backward(fidx.numel(), self.cfg.slam.ray_groups,
                                    self.ray_loss(fidx, uv, rgb, depth, z), params, timers, "map")
        with timers.section("map_optimiser"):
            self._damped_step()
        return loss

    def _damped_step(self) -> None:
        """The optimiser's step; with ``damp``, each frame's translation moves by its filter
        times the step the optimiser took; with ``step_scale``, each frame's pose (translation
        and quaternion) by its factor times that step."""
        if self.pose_param is None or self.damp is None and self.step_scale is None:
            self.optimizer.step()
            return
        scale = self.step_scale
        before = self.pose_param.detach()[:, :3 if scale is None else 7].clone()
        self.optimizer.step()
        with torch.no_grad():
            if scale is not None:
                step = (self.pose_param - before) * scale
                self.pose_param.copy_(before + step)
                before = before[:, :3]
            if self.damp is not None:
                step = self.pose_param[:, :3] - before
                self.pose_param[:, :3] = before + (self.damp @ step[:, :, None])[:, :, 0]

    def ray_loss(self, fidx: Tensor, uv: Tensor, rgb: Tensor, depth: Tensor, z: Tensor
                 ) -> Callable[[int, int], Tensor]:
        """The torch code's loss of rays ``lo:hi`` of a draw (frame ids, pixels, colours, depths
        and sample depths), as a function of ``(lo, hi)`` (:func:`spslam.raygroups.grouped_backward`
        takes it)."""

        def loss_fn(lo: int, hi: int) -> Tensor:
            ray_poses = self._ray_poses(fidx[lo:hi])
            origins, dirs = pixel_rays(uv[lo:hi].to(ray_poses.dtype), self.K, ray_poses)
            out = render_rays(self.field, origins, dirs, depth[lo:hi], self.cfg, z=z[lo:hi])
            return total_loss(out, rgb[lo:hi], depth[lo:hi], self.cfg.loss,
                              self.cfg.volume.truncation)[0]

        return loss_fn

    def _fused_backward(self, tables: native.RenderTables, fidx: Tensor, uv: Tensor,
                        rgb: Tensor, depth: Tensor, z: Tensor, params: list[Tensor],
                        timers: Timers) -> Tensor:
        """The loss of the rays and its gradient written to every parameter's ``.grad`` (zeros
        where it does not reach), with the fused renderer (:func:`spslam.native.render_grads`);
        the kernel's forward and backward parts go to ``map_forward`` and ``map_backward``."""
        field, lw = self.field, self.cfg.loss
        with torch.set_grad_enabled(self.pose_param is not None):
            ray_poses = self._ray_poses(fidx)
            origins, dirs = pixel_rays(uv.to(ray_poses.dtype), self.K, ray_poses)
        res = native.render_grads(tables, origins.detach(), dirs.detach(), z, depth, rgb,
                                  self.cfg.volume.truncation, self.cfg.render.color_min_weight,
                                  (lw.rgb, lw.depth, lw.sdf, lw.free_space))
        timers.add("map_forward", res.seconds[0])
        t0 = time.perf_counter()
        grads: dict[int, Tensor] = {id(field.volume.embeddings): res.embeddings,
                                    id(field.triplane.features): res.features}
        for seq, packed in ((field.geo_decoder, res.geo), (field.color_decoder, res.color)):
            layers = mlp_linears(seq) or []  # render_tables checked they are mlp() stacks
            for p, g in zip((q for lin in layers for q in (lin.weight, lin.bias)),
                            native.unpack_mlp(packed, layers), strict=True):
                grads[id(p)] = g
        if self.pose_param is not None:
            (g_pose,) = torch.autograd.grad(
                [origins, dirs], [self.pose_param],
                [res.g_origins.to(origins.dtype), res.g_dirs.to(dirs.dtype)])
            grads[id(self.pose_param)] = g_pose
        for p in params:
            got = grads.get(id(p))
            p.grad = torch.zeros_like(p) if got is None else got.to(p.dtype)
        timers.add("map_backward", res.seconds[1] + time.perf_counter() - t0)
        return res.loss.detach().to(origins.dtype)

    def write_poses(self, poses: Tensor) -> None:
        """Copy the optimised poses, quaternions normalised (qw >= 0), into rows ``frame_ids`` of
        the (N, 7) ``poses``; nothing when the poses are not optimised."""
        if self.pose_param is None:
            return
        with torch.no_grad():
            q = self.pose_param[:, 3:] / self.pose_param[:, 3:].norm(dim=1, keepdim=True)
            q = torch.where(q[:, 3:] < 0, -q, q)
            poses[self.frame_ids[self.movable]] = torch.cat([self.pose_param[:, :3], q],
                                                            dim=1).to(poses)

    def state_dict(self) -> dict:
        """The optimised poses and the optimiser state (tensors and plain data)."""
        pose = None if self.pose_param is None else self.pose_param.detach().cpu().clone()
        return {"pose_param": pose, "optimizer": self.optimizer.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        """Restore a :meth:`state_dict` into an object built over the same field and frames."""
        if (state["pose_param"] is None) != (self.pose_param is None):
            raise ValueError("saved joint optimisation does not match (pose optimisation)")
        if self.pose_param is not None:
            with torch.no_grad():
                self.pose_param.copy_(state["pose_param"])
        self.optimizer.load_state_dict(state["optimizer"])


def map_step(field, poses: Tensor, frame_ids: Tensor, pixeldb: PixelDB, K: Tensor, cfg: Config,
             gen: torch.Generator, iters: int | None = None, optimise_poses: bool = True,
             timers: Timers = NULL_TIMERS, damp: Tensor | None = None,
             step_scale: Tensor | None = None) -> MapResult:
    """Run ``iters`` (default ``cfg.mapping.iters``) joint iterations with a fresh optimiser and
    the mapping learning rates; updates ``poses`` in place.

    Args:
        field: the scene field (optimised).
        poses: (N, 7) all frames' poses; rows ``frame_ids`` are optimised (row 0 stays fixed).
        frame_ids: (F,) int64 selected frame ids, all present in ``pixeldb``.
        K: (3, 3) intrinsics; gen: CPU generator of pixel and sample draws.
        timers: where each iteration's forward, backward and optimiser times go.
        damp: (F, 3, 3) filters of the frames' translation steps, or None.
        step_scale: (F,) factors of the frames' pose steps, or None.
    """
    iters = cfg.mapping.iters if iters is None else iters
    joint = JointOptimisation(field, poses, frame_ids, pixeldb, K, cfg, cfg.mapping.pixels,
                              cfg.mapping.lr, optimise_poses, damp=damp, step_scale=step_scale)
    values = []
    for _ in range(iters):
        loss = joint.iteration(gen, timers)
        if loss is None:
            break
        values.append(loss)
    joint.write_poses(poses)
    losses = [float(v) for v in torch.stack(values).cpu()] if values else []  # one host sync
    return MapResult(losses, int(joint.frame_ids.numel()))
