"""SLAM benchmark: accuracy and speed of the slam stage on generated scenes (and real data).

For each case: generate the scene (cached under ``bench/cache/``), ingest it, run the slam stage
with the recipe's settings, and measure ATE RMSE against the ground truth (rigid SE(3) alignment;
also after a similarity alignment, with its scale: a stretched or shrunk path shows there),
frames per second over the run, tracking / mapping ms per iteration, peak RSS and model size.
Results go to ``bench/results/slam-<date>-<host>.json`` and a Markdown table beside it.

Run on a quiet machine: two multi-threaded jobs at once on 2 cores slow each by several times.

    python bench/bench_slam.py                 # 300-frame 640x480 clean and noisy scenes
    python bench/bench_slam.py --quick         # 60 frames at 320x240, minutes
    python bench/bench_slam.py --case clean --set tracking.iters=4
"""

from __future__ import annotations

import resource
import sys
import time
from pathlib import Path

# this checkout's pipeline and spslam, and the benchmarks' helpers, first on the path
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from benchlib import bench_main, ingested, profile_table, verdict_fields

from pipeline.io.mcap_io import ScanReader
from pipeline.io.trajectory import read_tum
from pipeline.stages import slam
from spslam.traj_metrics import ate


def run_case(name: str, case: dict, sets: list[str], cache: Path, work: Path) -> dict:
    got = ingested(name, case, sets, cache, work)
    if got is None:
        return {"case": name, "skipped": "source not present"}
    ws, cfg = got
    t0 = time.perf_counter()
    res = slam.run(ws, cfg, force=True, log=print)
    wall = time.perf_counter() - t0
    t_est, p_est = read_tum(ws.artifact("slam", "trajectory"))
    gt = [(f.timestamp, f.pose_gt) for f in ScanReader(ws.artifact("ingest", "scan"))
          if f.pose_gt is not None]
    import numpy as np

    t_gt, p_gt = np.array([g[0] for g in gt]), np.stack([g[1] for g in gt])
    err = ate(t_est, p_est, t_gt, p_gt)
    sim = ate(t_est, p_est, t_gt, p_gt, align="sim3")  # a stretched or shrunk path shows here
    s = res.summary
    return {
        "case": name, "recipe": case["recipe"], "overrides": sets, "frames": res.frames,
        "ate_rmse_cm": round(err.rmse * 100, 3), "ate_max_cm": round(err.max * 100, 3),
        "ate_sim3_cm": round(sim.rmse * 100, 3), "sim3_scale": round(sim.scale, 5),
        "fps": round(res.frames / wall, 3), "wall_s": round(wall, 1),
        "track_ms_per_iter": s.get("track_ms_per_iter"),
        "map_ms_per_iter": s.get("map_ms_per_iter"),
        "voxels": s.get("voxels"), "model_mb": s.get("model_mb"),
        "model_volume_mb": s.get("model_volume_mb"),
        "model_triplane_mb": s.get("model_triplane_mb"), "pixeldb_mb": s.get("pixeldb_mb"),
        "steady_fps": s.get("steady_fps"), "frame_ms_per_hundred": s.get("frame_ms_per_hundred"),
        "profile_ms_per_frame": s.get("profile_ms_per_frame"),
        "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
        **verdict_fields(s.get("health")),
    }


def _table(rows: list[dict]) -> str:
    cols = ["case", "seed", "frames", "ate_rmse_cm", "ate_rmse_cm_std", "ate_sim3_cm",
            "sim3_scale", "fps", "steady_fps",
            "track_ms_per_iter", "map_ms_per_iter", "voxels", "model_mb", "model_volume_mb",
            "model_triplane_mb", "peak_rss_mb", "verdict", "flagged"]
    out = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in rows:
        out.append("| " + " | ".join(str(r.get(c, r.get("skipped", ""))) for c in cols) + " |")
    return "\n".join(out) + "\n" + profile_table(rows)


def main() -> int:
    return bench_main(__doc__, "slam", "slam-", run_case, _table)


if __name__ == "__main__":
    raise SystemExit(main())
