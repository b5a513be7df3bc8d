"""Fused mapping in lockstep with the torch code: every mapping iteration of a whole SLAM loop
computes its loss and gradients both ways, on the same rays and samples, and logs how far apart
they are.

The loop is the slam stage's (``SpSlam``) with the recipe's settings; ``--set
render.fused_mapping=true`` (the default here) lets the fused kernel's gradients take the
optimiser's steps, ``false`` the torch code's, so each run reproduces one of the two slam passes
exactly and shows what the other path would have computed at each of its iterations. Per run:
the largest relative difference of the loss and of each parameter group's gradient (the
difference's norm over the torch gradient's norm) over all iterations, the largest relative
difference of one frame's pose gradient, the elements whose gradient is exactly zero in one
path only (and the largest such gradient in the other), and the final ATE.

    python bench/bench_lockstep.py --case clean --seeds 0
    python bench/bench_lockstep.py --case clean --seeds 0 --set render.fused_mapping=false
"""

from __future__ import annotations

import sys
import time
import warnings
from pathlib import Path

import numpy as np
import torch

# this checkout's pipeline and spslam, and the benchmarks' helpers, first on the path
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from benchlib import bench_main, ingested, markdown_table

from pipeline.io.loaders import setup_torch
from pipeline.io.mcap_io import ScanReader
from spslam import mapping
from spslam.raygroups import grouped_backward
from spslam.render import ray_samples
from spslam.slam import SpSlam
from spslam.traj_metrics import ate


class Lockstep:
    """``JointOptimisation.iteration`` computing both paths' gradients (the fused one's only
    where the field has render tables) and stepping with the configured one's."""

    def __init__(self) -> None:
        self.iterations = self.compared = self.zero_one_path = 0
        self.loss = self.pose_row = self.zero_one_path_max = 0.0
        self.groups: dict[str, float] = {}

    def iteration(self, joint, gen: torch.Generator, timers=mapping.NULL_TIMERS):
        fidx, uv, rgb, depth = joint.pixeldb.sample(joint.frame_ids, joint.per_frame, gen)
        if fidx.numel() == 0:
            return None
        z = ray_samples(depth, joint.cfg, gen)
        named = [(g["name"], p) for g in joint.optimizer.param_groups for p in g["params"]
                 if p.requires_grad]
        params = [p for _, p in named]
        joint.optimizer.zero_grad(set_to_none=True)
        loss_t = grouped_backward(fidx.numel(), joint.cfg.slam.ray_groups,
                                  joint.ray_loss(fidx, uv, rgb, depth, z), params)
        g_t = [p.grad.clone() for p in params]
        tables = joint.field.render_tables()
        use, loss = g_t, loss_t
        if tables is not None:
            joint.optimizer.zero_grad(set_to_none=True)
            loss_f = joint._fused_backward(tables, fidx, uv, rgb, depth, z, params,
                                           mapping.NULL_TIMERS)
            g_f = [p.grad.clone() for p in params]
            self._compare(named, g_t, g_f, float(loss_t), float(loss_f))
            if joint.cfg.render.fused_mapping:
                use, loss = g_f, loss_f
        for p, g in zip(params, use, strict=True):
            p.grad = g
        joint.optimizer.step()
        self.iterations += 1
        return loss

    def _compare(self, named, g_t, g_f, loss_t: float, loss_f: float) -> None:
        self.compared += 1
        self.loss = max(self.loss, abs(loss_f - loss_t) / max(abs(loss_t), 1e-30))
        for k, ((name, _), a, b) in enumerate(zip(named, g_t, g_f, strict=True)):
            # the tables and poses grow: one entry each; the decoders' parameters by shape
            key = f"{name}[{k}]{list(a.shape)}" if name == "decoders" else name
            rel = float((a - b).norm() / a.norm().clamp_min(1e-30))
            self.groups[key] = max(self.groups.get(key, 0.0), rel)
            odd = (a == 0) != (b == 0)
            if bool(odd.any()):
                self.zero_one_path += int(odd.sum())
                self.zero_one_path_max = max(self.zero_one_path_max,
                                             float((a - b)[odd].abs().max()))
            if name == "poses":
                rows = (a - b).norm(dim=1) / a.norm(dim=1).clamp_min(1e-30)
                self.pose_row = max(self.pose_row, float(rows.max()))


def _loop(ws, cfg) -> tuple[SpSlam, list[float], list[np.ndarray], bool]:
    """The slam stage's loop over the ingested scan; its stamps and ground-truth poses, and
    whether every frame had one."""
    setup_torch(cfg)
    reader = ScanReader(ws.artifact("ingest", "scan"))
    K = torch.tensor(reader.info.K, dtype=torch.float32)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        loop = SpSlam(cfg, K, reader.info.width, reader.info.height)
    stamps: list[float] = []
    gts: list[np.ndarray] = []
    complete = True
    for f in reader.iter_frames(0):
        loop.step(torch.from_numpy(f.rgb.copy()), torch.from_numpy(f.depth.copy()))
        stamps.append(f.timestamp)
        if f.pose_gt is None:
            complete = False
        else:
            gts.append(f.pose_gt)
    return loop, stamps, gts, complete


def _ate_cm(loop: SpSlam, stamps: list[float], gts: list[np.ndarray]) -> float:
    est = loop.poses_matrix().cpu().numpy().astype(np.float64)
    return round(ate(np.array(stamps), est, np.array(stamps), np.stack(gts)).rmse * 100, 3)


def plain_ate_cm(case: dict, sets: list[str], cache: Path, work: Path) -> float:
    """The ATE of the same loop without the comparison (for checking it has no side effects)."""
    got = ingested("plain", case, sets, cache, work)
    assert got is not None
    loop, stamps, gts, _ = _loop(*got)
    return _ate_cm(loop, stamps, gts)


def run_case(name: str, case: dict, sets: list[str], cache: Path, work: Path) -> dict:
    got = ingested(name, case, ["render.fused_mapping=true", *sets], cache, work)
    if got is None:
        return {"case": name, "skipped": "source not present"}
    ws, cfg = got
    lock = Lockstep()
    original = mapping.JointOptimisation

    class LockstepJoint(mapping.JointOptimisation):
        def iteration(self, gen, timers=mapping.NULL_TIMERS):
            return lock.iteration(self, gen, timers)

    setattr(mapping, "JointOptimisation", LockstepJoint)  # noqa: B010 (map_step builds it)
    t0 = time.perf_counter()
    try:
        loop, stamps, gts, complete = _loop(ws, cfg)
    finally:
        setattr(mapping, "JointOptimisation", original)  # noqa: B010
    wall = time.perf_counter() - t0
    row = {"case": name, "recipe": case["recipe"], "overrides": sets, "frames": len(stamps),
           "steps_with": "fused" if cfg.render.fused_mapping else "torch",
           "iterations": lock.iterations, "compared": lock.compared,
           "max_rel_loss": float(f"{lock.loss:.3g}"),
           "max_rel_pose_row": float(f"{lock.pose_row:.3g}"),
           "zero_in_one_path": lock.zero_one_path,
           "zero_in_one_path_max": float(f"{lock.zero_one_path_max:.3g}"),
           "max_rel_grad": {k: float(f"{v:.3g}") for k, v in lock.groups.items()},
           "wall_s": round(wall, 1)}
    if complete:
        row["ate_rmse_cm"] = _ate_cm(loop, stamps, gts)
    return row


def _table(rows: list[dict]) -> str:
    cols = ["case", "seed", "overrides", "frames", "steps_with", "iterations", "compared",
            "ate_rmse_cm", "max_rel_loss", "max_rel_pose_row", "zero_in_one_path",
            "zero_in_one_path_max", "max_rel_grad", "wall_s"]
    return markdown_table(rows, cols, lambda c, v: ", ".join(f"{k} {x:.1e}" for k, x in v.items())
                          if isinstance(v, dict) else v)


def main() -> int:
    return bench_main(__doc__, "lockstep", "lockstep-", run_case, _table)


if __name__ == "__main__":
    raise SystemExit(main())
