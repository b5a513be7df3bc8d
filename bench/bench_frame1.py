"""Frame-1 benchmark: how far the second frame lands from its true pose relative to frame 0.

Frame 1 is the one frame tracking starts without a velocity prediction (``tracking.odometry``
decides its start). Per run, with the ``base`` recipe (the paper's tracking iterations) on the
generated scenes:

- **as tracked**: the SLAM loop over frames 0 and 1 only, so frame 1's pose is the tracker's
  (mapping has not yet moved it);
- **final**: the slam stage over the whole scan; frame 1 in its trajectory, after every mapping
  step that optimised it, and the ATE of the whole trajectory.

Each error is that of the relative pose ``T_0^-1 T_1`` against the ground truth's, in cm and
degrees.

    python bench/bench_frame1.py --quick --split tune            # 60 f 320x240, default scene 0
    python bench/bench_frame1.py --quick --split tune-wide
    python bench/bench_frame1.py --quick --split tune --set tracking.odometry=none
"""

from __future__ import annotations

import itertools
import sys
import warnings
from pathlib import Path

import numpy as np
import torch

# this checkout's pipeline and spslam, and the benchmarks' helpers, first on the path
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from benchlib import bench_main, ingested

from pipeline.io.loaders import setup_torch
from pipeline.io.mcap_io import ScanReader
from pipeline.io.trajectory import read_tum
from pipeline.stages import slam
from spslam.slam import SpSlam
from spslam.traj_metrics import ate

RECIPE = "base"
"""The recipe every case runs with: the one whose 6 tracking iterations left frame 1 off."""


def relative_error(p0: np.ndarray, p1: np.ndarray, g0: np.ndarray, g1: np.ndarray
                   ) -> tuple[float, float]:
    """(cm, degrees) between the estimated relative pose ``p0^-1 p1`` and the true ``g0^-1 g1``
    (4x4 camera-to-world each)."""
    err = np.linalg.inv(np.linalg.inv(g0) @ g1) @ (np.linalg.inv(p0) @ p1)
    cos = np.clip((np.trace(err[:3, :3]) - 1) / 2, -1.0, 1.0)
    return float(np.linalg.norm(err[:3, 3]) * 100), float(np.degrees(np.arccos(cos)))


def as_tracked(reader: ScanReader, cfg) -> np.ndarray:
    """Frame 1's camera-to-world pose after the SLAM loop tracked it (frames 0 and 1 only)."""
    K = torch.tensor(reader.info.K, dtype=torch.float32)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        loop = SpSlam(cfg, K, reader.info.width, reader.info.height)
    for f in itertools.islice(reader.iter_frames(0), 2):
        loop.step(torch.from_numpy(f.rgb.copy()), torch.from_numpy(f.depth.copy()))
    poses = loop.poses_matrix().cpu().numpy().astype(np.float64)
    return np.linalg.inv(poses[0]) @ poses[1]


def run_case(name: str, case: dict, sets: list[str], cache: Path, work: Path) -> dict:
    got = ingested(name, {**case, "recipe": RECIPE}, sets, cache, work)
    if got is None:
        return {"case": name, "skipped": "source not present"}
    ws, cfg = got
    setup_torch(cfg)
    reader = ScanReader(ws.artifact("ingest", "scan"))
    gt = [f.pose_gt for f in itertools.islice(reader.iter_frames(0), 2) if f.pose_gt is not None]
    if len(gt) < 2:
        return {"case": name, "skipped": "frames 0 and 1 need ground-truth poses"}
    tracked = as_tracked(reader, cfg)
    t_cm, t_deg = relative_error(np.eye(4), tracked, gt[0], gt[1])
    slam.run(ws, cfg, force=True, log=lambda m: None)
    stamps, est = read_tum(ws.artifact("slam", "trajectory"))
    f_cm, f_deg = relative_error(est[0], est[1], gt[0], gt[1])
    truth = [(f.timestamp, f.pose_gt) for f in reader if f.pose_gt is not None]
    err = ate(stamps, est, np.array([t for t, _ in truth]), np.stack([p for _, p in truth]))
    return {"case": name, "recipe": RECIPE, "overrides": sets, "frames": len(stamps),
            "frame1_tracked_cm": round(t_cm, 3), "frame1_tracked_deg": round(t_deg, 3),
            "frame1_final_cm": round(f_cm, 3), "frame1_final_deg": round(f_deg, 3),
            "ate_rmse_cm": round(err.rmse * 100, 3)}


COLUMNS = ["case", "scene", "seed", "frames", "frame1_tracked_cm", "frame1_tracked_deg",
           "frame1_final_cm", "frame1_final_deg", "ate_rmse_cm"]


def _table(rows: list[dict]) -> str:
    sets = [s for s in (rows[0].get("overrides", []) if rows else []) if
            not s.startswith("seed=")]
    out = [f"Recipe `{RECIPE}`; overrides: {' '.join(sets) or 'none'}", "",
           "| " + " | ".join(COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    for r in rows:
        out.append("| " + " | ".join(str(r.get(c, r.get("skipped", ""))) for c in COLUMNS)
                   + " |")
    return "\n".join(out) + "\n"


def main() -> int:
    return bench_main(__doc__, "frame1", "frame1-", run_case, _table)


if __name__ == "__main__":
    raise SystemExit(main())
