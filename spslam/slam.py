"""The SP-SLAM loop. Its whole state is a state dict of tensors and plain data, saved and resumed.

For every frame ``k``:

1. **Tracking.** Frame 0 is the identity. Later frames start from a constant-velocity prediction
   and are tracked against the frozen field (:mod:`spslam.tracking`); frame 1, which has no
   velocity yet, starts from frame 0's pose with ``tracking.iters_no_velocity`` iterations. With
   ``tracking.enabled`` false the ground-truth pose is used instead (mapping-only runs). A
   frame whose surfaces leave a direction of translation unconstrained (two walls;
   :mod:`spslam.constraint`, ``tracking.weak_geometry``) starts from RGB-D odometry, and
   tracking and mapping damp its translation steps along that direction.
2. **Encoding and fusion.** The depth is back-projected with the tracked pose, encoded by the
   point encoder at voxel corners and fused into the global sparse volume.
3. **Pixel database.** ``Mk`` random pixels of the frame are stored.
4. **Mapping** every ``mapping.every`` frames (and on frame 0, with ``mapping.iters_first``
   iterations): select frames (:mod:`spslam.selection`) and optimise the scene and their poses
   (:mod:`spslam.mapping`).
5. **Health.** Each frame's valid-depth fraction, tracking loss against the running median, pose
   jump from the tracking start, fraction of its depth points on the map built so far and the
   weakest direction of its normals' scatter are
   recorded and flagged against ``health.*`` (:mod:`spslam.health`); :meth:`SpSlam.verdict`
   judges the scan. The running statistics come from the per-frame stats, part of the state.

All randomness comes from one CPU generator seeded with ``cfg.seed``; its state is part of the
state dict, so a resumed run continues the same random sequence and, on the CPU with
deterministic settings, gives the same numbers as an uninterrupted run.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import torch
from torch import Tensor

from spslam.config import Config
from spslam.constraint import normal_scatter, smallest_share, step_filter, step_filters
from spslam.encoder import load_encoder, load_prior_decoder
from spslam.field import SceneField
from spslam.geometry import matrix_to_pose7, pose7_to_matrix
from spslam.health import (
    FrameHealth,
    ScanVerdict,
    depth_fraction,
    loss_ratio,
    map_hit,
    map_seen,
    pose_jump,
    scan_verdict,
)
from spslam.mapping import map_step
from spslam.odometry import require_open3d, rgbd_odometry
from spslam.pixeldb import PixelDB
from spslam.selection import covisibility, select_frames, select_keyframes
from spslam.timing import Timers
from spslam.tracking import constant_velocity, track_frame, trust_region

IDENTITY7 = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0)


RISE_WINDOW = 3
"""Frames of the short median of ``tracking.recover_rise``."""


@dataclass
class FrameStats:
    """Per-frame record of the loop (plain data)."""

    frame: int
    track_loss: float
    track_iters: int
    track_ms: float
    map_iters: int
    map_ms: float
    map_loss: float
    voxels: int
    no_depth: bool = False
    """The frame had no valid depth (``slam.min_depth_fraction``): not tracked, not mapped."""
    frame_ms: float = 0.0
    """Wall time of the whole step: tracking, encoding, pixel database, selection, mapping."""
    depth_fraction: float = float("nan")
    loss_ratio: float = float("nan")
    jump_m: float = float("nan")
    jump_deg: float = float("nan")
    map_hit: float = float("nan")
    geometry: float = float("nan")
    """The health measures (:class:`spslam.health.FrameHealth`)."""
    flags: str = ""
    """The health flags this frame raised, ';'-separated names (empty: none)."""

    def flag_list(self) -> list[str]:
        return self.flags.split(";") if self.flags else []


class SpSlam:
    """Incremental SP-SLAM over frames of one camera.

    Args:
        cfg: the resolved config.
        K: (3, 3) intrinsics; width, height: image size.
    """

    def __init__(self, cfg: Config, K: Tensor, width: int, height: int):
        self.cfg = cfg
        self.device = torch.device(cfg.device)
        self.K = K.to(self.device, torch.float32)
        self.width, self.height = width, height
        self.gen = torch.Generator().manual_seed(cfg.seed)
        self.field = SceneField(cfg, self.device)
        self.encoder = load_encoder(cfg.encoder.weights, cfg.seed, self.device, cfg.encoder.hidden,
                                    cfg.volume.embed_dim)
        if cfg.encoder.init == "encoder" and cfg.encoder.init_decoder \
                and cfg.encoder.weights != "random":
            d = cfg.decoder
            load_prior_decoder(cfg.encoder.weights, self.field.geo_decoder,
                               {"hidden": d.hidden, "layers": d.layers,
                                "point_input": d.point_input})
        self.pixeldb = PixelDB(cfg.pixeldb.per_frame, self.device,
                               min_depth=cfg.volume.min_depth, max_depth=cfg.volume.max_depth)
        self.poses = torch.zeros(0, 7, device=self.device)
        self.covis_pts = torch.zeros(0, cfg.mapping.covis_samples, 3, device=self.device)
        # every frame's normal scatter (camera frame; NaN without one): spslam.constraint
        self.scatter = torch.zeros(0, 3, 3, dtype=torch.float64)
        self.covis_valid = torch.zeros(0, cfg.mapping.covis_samples, dtype=torch.bool,
                                       device=self.device)
        self.keyframes: list[int] = []
        self.skipped: list[int] = []  # frames without valid depth
        self.recovered: list[int] = []  # frames re-tracked from odometry (tracking.recover_ratio)
        self.reference: dict | None = None  # the odometry reference frame (spslam.odometry)
        if self._uses_odometry():
            require_open3d()
        self.stats: list[FrameStats] = []
        self.timers = Timers()  # wall time per section of the loop (spslam.timing)

    @property
    def num_frames(self) -> int:
        return int(self.poses.shape[0])

    def poses_matrix(self) -> Tensor:
        """(N, 4, 4) estimated camera-to-world poses."""
        return pose7_to_matrix(self.poses.detach())

    # ---------------------------------------------------------------------------------- loop
    def step(self, rgb: Tensor, depth: Tensor, gt_pose: Tensor | None = None) -> FrameStats:
        """Process the next frame: rgb (H, W, 3) uint8, depth (H, W) float metres (0 invalid),
        gt_pose (4, 4) used only when tracking is disabled."""
        k = self.num_frames
        t_step = time.perf_counter()
        rgb = rgb.to(self.device)
        depth = depth.to(self.device, torch.float32)
        v = self.cfg.volume
        dfrac = depth_fraction(depth, v.min_depth, v.max_depth)
        if dfrac < self.cfg.slam.min_depth_fraction:
            return self._skip_frame(k, rgb, depth, gt_pose, FrameHealth(dfrac))
        with self.timers.section("health"):
            scatter = normal_scatter(depth, self.K, v.min_depth, v.max_depth)
        t0 = time.perf_counter()
        pose, loss, iters, start = self._track(k, rgb, depth, gt_pose, scatter)
        track_ms = (time.perf_counter() - t0) * 1e3
        self._keep_reference(k, rgb, depth)
        with self.timers.section("health"):
            health = self._health(depth, pose, loss, start, dfrac, scatter)
        self.poses = torch.cat([self.poses, pose[None].to(self.poses)])
        self._keep_scatter(scatter)
        if self.held_out(k):  # tracked only: an empty pixel-database entry, nothing fused
            self.pixeldb.add_frame(k, rgb, torch.zeros_like(depth), self.gen)
        else:
            with self.timers.section("encode"):
                self.field.integrate(depth, self.K, pose, self.encoder, self.cfg, self.gen)
            with self.timers.section("pixeldb"):
                self.pixeldb.add_frame(k, rgb, depth, self.gen)
        self._add_covis_points(k)
        if self.cfg.mapping.strategy == "keyframe" and k % self.cfg.mapping.keyframe_every == 0:
            self.keyframes.append(k)
        t1 = time.perf_counter()
        map_iters, map_loss = self._map(k)
        t2 = time.perf_counter()
        stats = FrameStats(k, loss, iters, track_ms, map_iters, (t2 - t1) * 1e3, map_loss,
                           self.field.volume.num_voxels, frame_ms=(t2 - t_step) * 1e3,
                           **self._health_fields(health))
        self.stats.append(stats)
        return stats

    def has_depth(self, depth: Tensor) -> bool:
        """Whether (H, W) ``depth`` has enough valid pixels to track and map the frame."""
        v = self.cfg.volume
        return depth_fraction(depth, v.min_depth, v.max_depth) >= self.cfg.slam.min_depth_fraction

    def _health(self, depth: Tensor, pose: Tensor, loss: float, start: Tensor | None,
                dfrac: float, scatter: Tensor | None) -> FrameHealth:
        """The health measures of a tracked frame, before it enters the map."""
        hc, v = self.cfg.health, self.cfg.volume
        h = FrameHealth(dfrac, loss_ratio(loss, [s.track_loss for s in self.stats],
                                          hc.loss_window, hc.loss_min_history),
                        geometry=smallest_share(scatter))
        if start is not None:
            h.jump_m, h.jump_deg = pose_jump(start, pose)
        h.map_hit = map_hit(self.field.volume, depth, self.K, pose, v.min_depth, v.max_depth,
                            hc.hit_stride)
        return h

    def _health_fields(self, health: FrameHealth) -> dict:
        return {**vars(health), "flags": ";".join(health.flags(self.cfg.health))}

    def verdict(self) -> ScanVerdict:
        """The scan verdict over the frames so far (:func:`spslam.health.scan_verdict`)."""
        return scan_verdict([s.flag_list() for s in self.stats], self.cfg.health)

    def _skip_frame(self, k: int, rgb: Tensor, depth: Tensor, gt_pose: Tensor | None,
                    health: FrameHealth) -> FrameStats:
        """Frame k without valid depth: the predicted (or ground-truth) pose, an empty pixel-
        database entry, no fusion, no mapping."""
        tc = self.cfg.tracking
        if not tc.enabled and gt_pose is not None:
            pose = matrix_to_pose7(gt_pose.to(self.device, torch.float64)).float()
        elif k >= 2 and tc.const_velocity:
            pose = constant_velocity(self.poses[k - 2], self.poses[k - 1])
        else:
            pose = self.poses[k - 1] if k else torch.tensor(IDENTITY7, device=self.device)
        self.poses = torch.cat([self.poses, pose.detach()[None].to(self.poses)])
        self._keep_scatter(None)
        self.pixeldb.add_frame(k, rgb, torch.zeros_like(depth), self.gen)
        self._add_covis_points(k)
        self.skipped.append(k)
        stats = FrameStats(k, float("nan"), 0, 0.0, 0, 0.0, float("nan"),
                           self.field.volume.num_voxels, no_depth=True,
                           **self._health_fields(health))
        self.stats.append(stats)
        return stats

    def held_out(self, k: int) -> bool:
        """Whether frame k is held out of the map (``mapping.heldout_every``)."""
        every = self.cfg.mapping.heldout_every
        return every > 0 and (k + 1) % every == 0

    def _track(self, k: int, rgb: Tensor, depth: Tensor, gt_pose: Tensor | None,
               scatter: Tensor | None = None):
        """(pose (7,), loss, iterations, the constant-velocity prediction tracking started from,
        or None without one: frame 0, frame 1, const_velocity off, tracking disabled)."""
        tc = self.cfg.tracking
        if not tc.enabled:
            if gt_pose is None:
                raise ValueError(f"frame {k}: tracking is disabled but the frame has no pose")
            pose = matrix_to_pose7(gt_pose.to(self.device, torch.float64)).float()
            return pose, float("nan"), 0, None
        if k == 0:
            return torch.tensor(IDENTITY7, device=self.device), float("nan"), 0, None
        slow = max(tc.iters, tc.iters_no_velocity)
        init, iters, predicted = self.poses[k - 1], slow, False
        if tc.const_velocity and k >= 2:
            init, iters = constant_velocity(self.poses[k - 2], self.poses[k - 1]), tc.iters
            predicted = True
        start = init
        weak = tc.weak_geometry_odometry and smallest_share(scatter) < tc.weak_geometry
        if tc.odometry == "always" or (tc.odometry == "first" and not predicted) \
                or self._unseen(depth, init) or weak:
            start = self._odometry_start(rgb, depth, init)
        frgb = rgb.float() / 255.0
        damp = self._damp(scatter, start)
        res = track_frame(self.field, frgb, depth, self.K, start, self.cfg, self.gen,
                          iters=iters, timers=self.timers, damp=damp)
        n_iters = len(res.losses)
        if start is not init and tc.odometry_trust_m > 0:
            res.pose = trust_region(start, res.pose, tc.odometry_trust_m, tc.odometry_trust_deg)
        if tc.recover_ratio > 0 and start is init:
            res, n_iters = self._recover(k, rgb, depth, init, res, n_iters, slow, damp)
        return res.pose, res.loss, n_iters, init if predicted else None

    def _keep_scatter(self, scatter: Tensor | None) -> None:
        S = torch.full((3, 3), float("nan"), dtype=torch.float64) if scatter is None \
            else scatter.detach().cpu().double()
        self.scatter = torch.cat([self.scatter, S[None]])

    def _map_damp(self, ids: Tensor) -> Tensor | None:
        """``mapping.weak_geometry``'s (F, 3, 3) filters of the pose steps of frames ``ids``
        (identity where a frame's surfaces constrain every direction), or None."""
        tau = self.cfg.mapping.weak_geometry
        if tau <= 0 or ids.numel() == 0:
            return None
        rows = ids.cpu()
        R = pose7_to_matrix(self.poses[ids].detach().double().cpu())[:, :3, :3]
        M = step_filters(self.scatter[rows], R, tau)
        return None if M is None else M.to(self.poses.device, self.poses.dtype)

    def _damp(self, scatter: Tensor | None, start: Tensor) -> Tensor | None:
        """``tracking.weak_geometry``'s filter of the translation steps of a frame whose
        normals' scatter is ``scatter`` (camera frame), starting at ``start``; or None."""
        R = pose7_to_matrix(start.detach().double())[:3, :3]
        M = step_filter(scatter, R, self.cfg.tracking.weak_geometry)
        return None if M is None else M.to(start.device, start.dtype)

    def _unseen(self, depth: Tensor, pose: Tensor) -> bool:
        """``tracking.odometry_coverage``: whether less than that fraction of the frame, at
        ``pose``, lies on the part of the map earlier frames observed."""
        tc, hc, v = self.cfg.tracking, self.cfg.health, self.cfg.volume
        if tc.odometry_coverage <= 0:
            return False
        with self.timers.section("health"):
            seen = map_seen(self.field.volume, depth, self.K, pose, v.min_depth, v.max_depth,
                            hc.hit_stride)
        return seen < tc.odometry_coverage  # NaN (empty map or no depth): False

    def _recover(self, k: int, rgb: Tensor, depth: Tensor, init: Tensor, res, n_iters: int,
                 slow: int, damp: Tensor | None = None):
        """``tracking.recover_ratio``: re-track frame k from the odometry start when its tracked
        loss spiked; the result of lower loss and the iterations spent in all."""
        tc, hc = self.cfg.tracking, self.cfg.health
        history = [s.track_loss for s in self.stats]
        ratio = loss_ratio(res.loss, history, hc.loss_window, hc.loss_min_history)
        if not ratio > tc.recover_ratio:  # NaN (too little history) too
            return res, n_iters
        if tc.recover_rise > 0 and not loss_ratio(res.loss, history, RISE_WINDOW, 1) \
                > tc.recover_rise:
            return res, n_iters
        alt = self._odometry_start(rgb, depth, init)
        if alt is init:
            return res, n_iters
        again = track_frame(self.field, rgb.float() / 255.0, depth, self.K, alt, self.cfg, self.gen,
                            iters=slow, timers=self.timers, damp=damp)
        self.recovered.append(k)
        if tc.odometry_trust_m > 0:
            again.pose = trust_region(alt, again.pose, tc.odometry_trust_m, tc.odometry_trust_deg)
        return (again if again.loss < res.loss else res), n_iters + len(again.losses)

    def _uses_odometry(self) -> bool:
        tc = self.cfg.tracking
        return tc.odometry != "none" or tc.recover_ratio > 0 or tc.odometry_coverage > 0 \
            or (tc.weak_geometry > 0 and tc.weak_geometry_odometry)

    def _keep_reference(self, k: int, rgb: Tensor, depth: Tensor) -> None:
        """Keep frame k's images as the next frame's odometry reference (when odometry is on),
        where they are: odometry reads them to the host only when it runs."""
        if self._uses_odometry():
            self.reference = {"frame": k, "rgb": rgb.detach(), "depth": depth.detach()}

    def _odometry_start(self, rgb: Tensor, depth: Tensor, init: Tensor) -> Tensor:
        """The tracking start from RGB-D odometry against the last tracked frame with depth,
        with ``init`` as its guess; ``init`` itself (the same object) where odometry fails."""
        ref = self.reference
        if ref is None:
            return init
        with self.timers.section("odometry"):
            v = self.cfg.volume
            prev = pose7_to_matrix(self.poses[ref["frame"]].detach().double().cpu())
            guess = torch.linalg.inv(prev) @ pose7_to_matrix(init.detach().double().cpu())
            T = rgbd_odometry(ref["rgb"], ref["depth"], rgb, depth, self.K, guess.numpy(),
                              v.min_depth, v.max_depth, scale=self.cfg.tracking.odometry_scale)
        if T is None:
            return init
        pose = matrix_to_pose7(prev @ torch.from_numpy(T))
        return pose.to(init)

    def _add_covis_points(self, k: int) -> None:
        s = self.cfg.mapping.covis_samples
        uv, _, d = self.pixeldb.frame_pixels(k)
        uv, d = uv[:s], d[:s]
        n = d.numel()
        pts = torch.zeros(1, s, 3, device=self.device)
        if n:
            x = (uv[:, 0].float() - self.K[0, 2]) / self.K[0, 0] * d
            y = (uv[:, 1].float() - self.K[1, 2]) / self.K[1, 1] * d
            pts[0, :n] = torch.stack([x, y, d], dim=-1)
        valid = torch.zeros(1, s, dtype=torch.bool, device=self.device)
        valid[0, :n] = True
        self.covis_pts = torch.cat([self.covis_pts, pts])
        self.covis_valid = torch.cat([self.covis_valid, valid])

    def covisibility(self, k: int) -> Tensor:
        """(k + 1,) co-visibility of every frame so far with frame k."""
        T = self.poses_matrix()
        return covisibility(self.covis_pts, self.covis_valid, T, T[k], self.K,
                            self.width, self.height)

    def _map(self, k: int) -> tuple[int, float]:
        mc = self.cfg.mapping
        if k % mc.every != 0 or mc.iters <= 0 and k > 0:
            return 0, float("nan")
        with self.timers.section("selection"):
            covis = self.covisibility(k).cpu()
            if mc.strategy == "keyframe":
                ids = select_keyframes(k, torch.tensor(self.keyframes, dtype=torch.int64), covis,
                                       mc, self.gen)
            else:
                ids = select_frames(k, covis, mc, self.gen)
            if mc.heldout_every > 0 or self.skipped:
                ids = ids[[not self.held_out(int(i)) and int(i) not in self.skipped for i in ids]]
        iters = mc.iters_first if k == 0 else mc.iters
        res = map_step(self.field, self.poses, ids, self.pixeldb, self.K, self.cfg, self.gen,
                       iters=iters,
                       optimise_poses=self.cfg.tracking.enabled and mc.optimise_poses,
                       timers=self.timers, damp=self._map_damp(ids),
                       step_scale=self._map_step_scale(k, ids))
        return len(res.losses), (res.losses[-1] if res.losses else float("nan"))

    def _map_step_scale(self, k: int, ids: Tensor) -> Tensor | None:
        """``mapping.pose_settle``'s (F,) factors of the pose steps of frames ``ids`` at frame
        ``k``, or None (off)."""
        settle = self.cfg.mapping.pose_settle
        if settle <= 0 or ids.numel() == 0:
            return None
        age = (k - ids.cpu().to(torch.float64)).clamp_min(1.0)
        return (settle / age).clamp_max(1.0).to(self.poses.device, self.poses.dtype)

    # ---------------------------------------------------------------------------------- state
    def state_dict(self) -> dict:
        """The whole state: tensors and plain data only (``torch.load(weights_only=True)``)."""
        return {
            "frame": self.num_frames,
            "field": self.field.state_dict(),
            "poses": self.poses.detach().cpu().clone(),
            "pixeldb": self.pixeldb.state_dict(),
            "covis_pts": self.covis_pts.cpu().clone(),
            "covis_valid": self.covis_valid.cpu().clone(),
            "keyframes": list(self.keyframes),
            "skipped": list(self.skipped),
            "recovered": list(self.recovered),
            "reference": None if self.reference is None else
            {k: v.cpu().clone() if torch.is_tensor(v) else v for k, v in self.reference.items()},
            "rng": self.gen.get_state(),
            "stats": [vars(s).copy() for s in self.stats],
            "timers": self.timers.state_dict(),
            "scatter": self.scatter.clone(),
        }

    def load_state_dict(self, state: dict) -> None:
        self.field.load_state_dict(state["field"])
        self.poses = state["poses"].to(self.device)
        self.pixeldb.load_state_dict(state["pixeldb"])
        self.covis_pts = state["covis_pts"].to(self.device)
        self.covis_valid = state["covis_valid"].to(self.device)
        self.keyframes = list(state["keyframes"])
        self.skipped = list(state.get("skipped", []))
        self.recovered = list(state.get("recovered", []))
        ref = state.get("reference")
        self.reference = None if ref is None else \
            {k: v.to(self.device) if torch.is_tensor(v) else v for k, v in ref.items()}
        self.gen.set_state(state["rng"])
        self.stats = [FrameStats(**s) for s in state["stats"]]
        self.timers.load_state_dict(state.get("timers", {}))
        # saved before the scatter was kept: unknown (NaN) for every frame
        self.scatter = state.get("scatter", torch.full((self.num_frames, 3, 3), float("nan"),
                                                       dtype=torch.float64)).clone()

