"""Global refinement after the SLAM pass: every frame's pose and the scene field, jointly.

The SLAM loop maps a few hundred frames at a time, so early frames are revisited less and less.
The refinement runs ``cfg.refine.iters`` joint iterations
(:class:`spslam.mapping.JointOptimisation`, the mapping step's own code) over *all* frames of the
pixel database: each iteration draws ``refine.pixels / N`` stored pixels of every one of the N
frames, so no frame is forgotten. One
Adam optimiser lives through all iterations; its learning rates (``refine.lr``) fall linearly to
``refine.lr_final`` of their value at the last iteration, a function of the iteration index only.
Frame 0's pose moves too unless ``refine.anchor_first`` (the map anchors the world frame).

The whole state (field, poses, optimiser, generator, iteration, losses) is a state dict of
tensors and plain data: a run resumed from it continues the same numbers. ``frame_losses``
measures the loss of every frame on a fixed pixel sample with deterministic samples, to compare
before and after.

Poses are (N, 7) ``(tx, ty, tz, qx, qy, qz, qw)``, camera-to-world, OpenCV camera frame.
"""

from __future__ import annotations

from typing import Callable

import torch
from torch import Tensor

from spslam.config import Config
from spslam.geometry import pixel_rays
from spslam.losses import total_loss
from spslam.mapping import JointOptimisation
from spslam.pixeldb import PixelDB
from spslam.render import render_rays

__all__ = ["Refinement", "frame_losses"]

_BASE_LR = {"embeddings": "embed", "planes": "plane", "decoders": "decoder", "poses": "pose"}


def _check_frames(poses: Tensor, pixeldb: PixelDB) -> Tensor:
    if poses.ndim != 2 or poses.shape[1] != 7:
        raise ValueError(f"poses must have shape (N, 7), got {tuple(poses.shape)}")
    ids = pixeldb.frame_ids
    if ids != list(range(poses.shape[0])):
        raise ValueError(f"the pixel database holds frames {ids[:3]}... ({len(ids)}), expected "
                         f"0 .. {poses.shape[0] - 1} for {poses.shape[0]} poses")
    return torch.tensor(ids, dtype=torch.int64)


class Refinement:
    """Joint refinement of all poses and the field.

    Args:
        field: the scene field after the SLAM pass (optimised in place).
        poses: (N, 7) the SLAM poses of frames 0 .. N-1, all in ``pixeldb``.
        pixeldb: the runtime pixel database of the SLAM pass.
        K: (3, 3) intrinsics; cfg: the config (``cfg.refine``, render, loss).
        state: a :meth:`state_dict` to resume from (it replaces the field's tensors and poses).
    """

    def __init__(self, field, poses: Tensor, pixeldb: PixelDB, K: Tensor, cfg: Config,
                 state: dict | None = None):
        ids = _check_frames(poses, pixeldb)
        self.cfg, self.field = cfg, field
        self.gen = torch.Generator().manual_seed(cfg.seed)
        self.iteration, self.losses = 0, []
        self.poses = poses.detach().clone()
        if state is not None:
            field.load_state_dict(state["field"])
            self.poses = state["poses"].to(poses)
        rc = cfg.refine
        self.joint = JointOptimisation(field, self.poses, ids, pixeldb, K.to(self.poses), cfg,
                                       rc.pixels, rc.lr, optimise_poses=rc.optimise_poses,
                                       anchor_first=rc.anchor_first)
        if state is not None:
            self.joint.load_state_dict(state["joint"])
            self.gen.set_state(state["rng"])
            self.iteration, self.losses = int(state["iteration"]), list(state["losses"])

    def _set_learning_rates(self) -> None:
        rc = self.cfg.refine
        frac = self.iteration / max(rc.iters - 1, 1)
        scale = 1.0 - (1.0 - rc.lr_final) * min(frac, 1.0)
        for group in self.joint.optimizer.param_groups:
            group["lr"] = getattr(rc.lr, _BASE_LR[group["name"]]) * scale

    def run(self, on_iteration: Callable[[int], None] | None = None, until: int | None = None
            ) -> list[float]:
        """Iterate up to iteration ``until`` (default and at most ``cfg.refine.iters``);
        ``on_iteration(i)`` is called after iteration i (the count done), e.g. to checkpoint.
        Returns the loss of every iteration so far."""
        stop = self.cfg.refine.iters if until is None else min(until, self.cfg.refine.iters)
        while self.iteration < stop:
            self._set_learning_rates()
            loss = self.joint.iteration(self.gen)
            if loss is None:
                break
            self.losses.append(float(loss))
            self.iteration += 1
            if on_iteration is not None:
                on_iteration(self.iteration)
        return list(self.losses)

    def refined_poses(self) -> Tensor:
        """(N, 7) the current poses, quaternions normalised (qw >= 0)."""
        out = self.poses.clone()
        self.joint.write_poses(out)
        return out

    def state_dict(self) -> dict:
        """The whole state: tensors and plain data only (``torch.load(weights_only=True)``)."""
        return {"iteration": self.iteration, "field": self.field.state_dict(),
                "poses": self.poses.cpu().clone(), "joint": self.joint.state_dict(),
                "rng": self.gen.get_state(), "losses": list(self.losses)}


def frame_losses(field, poses: Tensor, pixeldb: PixelDB, K: Tensor, cfg: Config,
                 per_frame: int) -> Tensor:
    """(N,) the training loss of each frame on its first ``per_frame`` stored pixels, rendered at
    bin-midpoint samples (deterministic) without gradients; NaN for a frame without pixels.

    Args:
        poses: (N, 7) poses of frames 0 .. N-1 (all in ``pixeldb``).
    """
    _check_frames(poses, pixeldb)
    out = torch.full((poses.shape[0],), float("nan"), dtype=torch.float64)
    with torch.no_grad():
        for k in range(poses.shape[0]):
            uv, rgb, depth = pixeldb.frame_pixels(k)
            uv, rgb, depth = uv[:per_frame], rgb[:per_frame], depth[:per_frame]
            if depth.numel() == 0:
                continue
            origins, dirs = pixel_rays(uv.to(poses.dtype), K.to(poses), poses[k])
            rendered = render_rays(field, origins, dirs, depth, cfg, generator=None)
            loss, _ = total_loss(rendered, rgb, depth, cfg.loss, cfg.volume.truncation)
            out[k] = float(loss)
    return out
