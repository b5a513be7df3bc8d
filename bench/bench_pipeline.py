"""Whole-pipeline benchmark (`make bench`): the stage chain on generated scenes and real data.

For each case: generate the scene (cached under ``bench/cache/``), then run the whole chain
(``spslam-pipeline run``: ingest -> slam -> refine -> mesh -> texture -> eval, the stages this
version has) in a fresh workspace, with the scene's ground-truth mesh when there is one. The
numbers are read back from the eval stage's ``metrics.json`` and the manifest, the same files a
user gets. Results go to ``bench/results/<date>-<host>.json`` and a Markdown table beside it.

The held-out protocol (``benchlib.SPLITS``): settings are chosen on the ``tune`` split (the
default family's scene 0, run seeds 0-2) or ``tune-wide`` (wide-family scenes 10-12) and judged on
``report`` (wide-family scenes 100-102, never used to choose settings). ``--split`` runs the
clean and noisy cases once per scene of the split and states the split in the Markdown.

Run on a quiet machine: two multi-threaded jobs at once on 2 cores slow each by several times.

    python bench/bench_pipeline.py --split report   # `make bench`: report split + real data
    python bench/bench_pipeline.py             # 300-frame 640x480 clean and noisy + 7-Scenes
    python bench/bench_pipeline.py --quick     # 60 frames at 320x240, minutes
    python bench/bench_pipeline.py --case clean --set tracking.iters=4
    python bench/bench_pipeline.py --case clean --seeds 0,1,2   # mean +- std over seeds
    python bench/bench_pipeline.py --quick --split report --case clean --seeds 100  # one scene
"""

from __future__ import annotations

import json
import shutil
import sys
import time
from pathlib import Path

# this checkout's pipeline and spslam, and the benchmarks' helpers, first on the path
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from benchlib import bench_main, profile_table, source, verdict_fields

from pipeline.io.trajectory import read_tum
from pipeline.recipes import load_recipe
from pipeline.runner import run_chain
from pipeline.workspace import Workspace
from spslam.traj_metrics import ate

COLUMNS = [("case", "case"), ("scene", "scene"), ("seed", "seed"), ("frames", "frames"),
           ("ATE cm", "ate_rmse_cm"),
           ("ATE sd", "ate_rmse_cm_std"), ("slam ATE cm", "slam_ate_rmse_cm"),
           ("slam ATE sd", "slam_ate_rmse_cm_std"), ("F1 %", "f1"), ("F1 sd", "f1_std"),
           ("acc %", "accuracy"), ("comp %", "completion"), ("acc cm", "accuracy_cm"),
           ("comp cm", "completion_cm"), ("fps", "average_fps"), ("steady fps", "steady_fps"),
           ("track fps", "tracking_fps"),
           ("track ms/it", "track_ms_per_iter"), ("map ms/it", "map_ms_per_iter"),
           ("peak RSS MB", "peak_rss_mb"), ("model MB", "model_mb"), ("total s", "total_s"),
           ("verdict", "verdict"), ("flagged", "flagged")]


def _recon(rec: dict | None) -> dict:
    """The reconstruction headline from eval's metrics (empty where there was no GT mesh)."""
    if not rec:
        return {}
    names = {"f1": "f1_pct", "accuracy": "accuracy_ratio_pct",
             "completion": "completion_ratio_pct", "accuracy_cm": "accuracy_cm",
             "completion_cm": "completion_cm"}
    return {k: None if rec.get(v) is None else round(rec[v], 2) for k, v in names.items()}


def _slam_ate_cm(ws: Workspace, cfg) -> float | None:
    """ATE of the slam stage's own trajectory (before refine), with eval's options and the ground
    truth eval wrote; None without one."""
    gt = ws.artifact("eval", "gt_trajectory")
    if not gt.is_file():
        return None
    t, P = read_tum(ws.artifact("slam", "trajectory"))
    tg, G = read_tum(gt)
    res = ate(t, P, tg, G, max_diff=cfg.eval.max_time_diff, align=cfg.eval.align)
    return round(100 * res.rmse, 3)


def _slam_profile(ws: Workspace) -> dict:
    """The slam stage's steady-state rate, ms per frame per hundred frames and profile (ms per
    frame by section), from its manifest record."""
    res = (ws.record("slam") or {}).get("result", {})
    return {k: res.get(k) for k in ("steady_fps", "frame_ms_per_hundred",
                                    "profile_ms_per_frame")}


def run_case(name: str, case: dict, sets: list[str], cache: Path, work: Path) -> dict:
    src = source(name, case, cache)
    if src is None:
        return {"case": name, "skipped": "source not present"}
    root = work / name
    shutil.rmtree(root, ignore_errors=True)
    ws = Workspace(root)
    cfg = load_recipe(case["recipe"], sets)
    gt_mesh = src / "mesh.ply" if (src / "mesh.ply").is_file() else None
    t0 = time.perf_counter()
    chain = run_chain(ws, cfg, src=src, gt_mesh=gt_mesh, echo=print)
    total = time.perf_counter() - t0
    m = json.loads(ws.artifact("eval", "metrics").read_text())
    run = m["run"]
    row = {"case": name, "recipe": case["recipe"], "overrides": sets, "frames": run["frames"],
           "ate_rmse_cm": round(100 * m["ate"]["rmse"], 3) if m.get("ate") else None,
           "slam_ate_rmse_cm": _slam_ate_cm(ws, cfg) if m.get("ate") else None,
           **_recon(m.get("reconstruction")),
           **{k: run.get(k) for k in ("average_fps", "tracking_fps", "track_ms_per_iter",
                                      "map_ms_per_iter", "peak_rss_mb", "peak_gpu_mb",
                                      "model_mb", "device")},
           "stage_wall_s": {k: v["wall_s"] for k, v in run.get("stages", {}).items()},
           **_slam_profile(ws), **verdict_fields(m.get("health")),
           "not_built": list(chain.not_built), "total_s": round(total, 1)}
    return row


def table(rows: list[dict]) -> str:
    out = ["| " + " | ".join(h for h, _ in COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    for r in rows:
        if "skipped" in r:
            out.append(f"| {r['case']} | skipped: {r['skipped']} |" + " |" * (len(COLUMNS) - 2))
            continue
        out.append("| " + " | ".join("" if r.get(k) is None else str(r[k]) for _, k in COLUMNS)
                   + " |")
    return "\n".join(out) + "\n" + profile_table(rows)


def main() -> int:
    return bench_main(__doc__, "pipeline", "", run_case, table)


if __name__ == "__main__":
    raise SystemExit(main())
