"""Joint-optimisation floor: the ATE that mapping alone leaves when tracking is perfect.

Every frame enters the SLAM loop at its ground-truth pose (relative to frame 0, which is the
SLAM world frame) instead of a tracked one; everything else is the slam stage's loop with the
recipe's settings, so mapping still optimises the selected frames' poses with the map. The ATE
of the final poses against the ground truth is then what the joint optimisation's own noise and
drift cost when tracking is perfect. The curve gives the ATE of all frames so far at every 50th
frame.

    python bench/bench_ba_floor.py --case clean --seeds 0,1
    python bench/bench_ba_floor.py --case clean --set mapping.lr.pose=0.0005
"""

from __future__ import annotations

import resource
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
from spslam.geometry import matrix_to_pose7
from spslam.slam import SpSlam
from spslam.traj_metrics import ate

CURVE_EVERY = 50


class GroundTruthEntry(SpSlam):
    """The SLAM loop with tracking replaced by the ground truth: frame k enters at
    ``T_gt(0)^-1 T_gt(k)``; mapping (and its pose optimisation) runs as configured."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.first_inv: np.ndarray | None = None

    def _track(self, k, rgb, depth, gt_pose, scatter=None):
        T = gt_pose.double().cpu().numpy()
        if self.first_inv is None:
            self.first_inv = np.linalg.inv(T)
        rel = torch.from_numpy(self.first_inv @ T)
        return matrix_to_pose7(rel).float().to(self.device), float("nan"), 0, None


def run_case(name: str, case: dict, sets: list[str], cache: Path, work: Path) -> dict:
    got = ingested(name, case, sets, cache, work)
    if got is None:
        return {"case": name, "skipped": "source not present"}
    ws, cfg = got
    if not cfg.tracking.enabled or not cfg.mapping.optimise_poses:
        raise SystemExit("bench_ba_floor measures mapping's pose optimisation: keep "
                         "tracking.enabled and mapping.optimise_poses true")
    setup_torch(cfg)
    reader = ScanReader(ws.artifact("ingest", "scan"))
    K = torch.tensor(reader.info.K, dtype=torch.float32)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        loop = GroundTruthEntry(cfg, K, reader.info.width, reader.info.height)
    stamps, gts, curve = [], [], {}
    t0 = time.perf_counter()
    for f in reader.iter_frames(0):
        if f.pose_gt is None:
            return {"case": name, "skipped": f"frame {f.index} has no ground-truth pose"}
        loop.step(torch.from_numpy(f.rgb.copy()), torch.from_numpy(f.depth.copy()),
                  torch.from_numpy(f.pose_gt))
        stamps.append(f.timestamp)
        gts.append(f.pose_gt)
        if (f.index + 1) % CURVE_EVERY == 0 and f.index > 0:
            est = loop.poses_matrix().cpu().numpy().astype(np.float64)
            curve[f.index + 1] = round(ate(np.array(stamps), est, np.array(stamps),
                                           np.stack(gts)).rmse * 100, 3)
            print(f"{name}: {f.index + 1} frames, ATE {curve[f.index + 1]} cm", flush=True)
    wall = time.perf_counter() - t0
    est = loop.poses_matrix().cpu().numpy().astype(np.float64)
    err = ate(np.array(stamps), est, np.array(stamps), np.stack(gts))
    sim = ate(np.array(stamps), est, np.array(stamps), np.stack(gts), align="sim3")
    return {
        "case": name, "recipe": case["recipe"], "overrides": sets, "frames": len(stamps),
        "ate_rmse_cm": round(err.rmse * 100, 3), "ate_max_cm": round(err.max * 100, 3),
        "ate_sim3_cm": round(sim.rmse * 100, 3), "sim3_scale": round(sim.scale, 5),
        "curve_cm": curve, "wall_s": round(wall, 1),
        "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
    }


def _table(rows: list[dict]) -> str:
    cols = ["case", "seed", "overrides", "frames", "ate_rmse_cm", "ate_rmse_cm_std",
            "ate_max_cm", "ate_sim3_cm", "sim3_scale", "curve_cm", "wall_s"]

    def cell(c: str, v):
        if c == "curve_cm" and isinstance(v, dict):
            return " / ".join(f"{k}: {x}" for k, x in v.items())
        return v

    return markdown_table(rows, cols, cell)


def main() -> int:
    return bench_main(__doc__, "ba-floor", "ba-floor-", run_case, _table)


if __name__ == "__main__":
    raise SystemExit(main())
