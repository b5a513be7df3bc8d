"""SLAM benchmark: accuracy and speed of the slam stage on generated scenes (and real data).

For each case: generate the scene (cached under ``bench/cache/``), ingest it, run the slam stage
with the recipe's settings, and measure ATE RMSE against the ground truth (rigid SE(3) alignment),
frames per second over the run, tracking / mapping ms per iteration, peak RSS and model size.
Results go to ``bench/results/slam-<date>-<host>.json`` and a Markdown table beside it.

Run on a quiet machine: two multi-threaded jobs at once on 2 cores slow each by several times.

    python bench/bench_slam.py                 # 300-frame 640x480 clean and noisy scenes
    python bench/bench_slam.py --quick         # 60 frames at 320x240, minutes
    python bench/bench_slam.py --case clean --set tracking.iters=4
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import shutil
import time
from pathlib import Path

from pipeline.mcap_io import ScanReader
from pipeline.recipes import load_recipe
from pipeline.stages import ingest, slam
from pipeline.synth import SynthOptions, generate
from pipeline.trajectory import read_tum
from pipeline.workspace import Workspace
from spslam.metrics import ate

HERE = Path(__file__).resolve().parent
SHARED = HERE.parent.parent / "shared" / "data"


def _cases(quick: bool) -> dict[str, dict]:
    n, w, h = (60, 320, 240) if quick else (300, 640, 480)
    return {
        "clean": {"synth": SynthOptions(frames=n, width=w, height=h, noise=False),
                  "recipe": "synthetic"},
        "noisy": {"synth": SynthOptions(frames=n, width=w, height=h, noise=True),
                  "recipe": "synthetic"},
        "7scenes-redkitchen": {"source": SHARED / "7scenes-redkitchen-150-199",
                               "recipe": "7scenes"},
    }


def _source(name: str, case: dict, cache: Path) -> Path | None:
    if "source" in case:
        return case["source"] if case["source"].is_dir() else None
    o = case["synth"]
    path = cache / f"{name}-{o.frames}-{o.width}x{o.height}"
    if not path.exists():
        generate(path, o)
    return path


def run_case(name: str, case: dict, sets: list[str], cache: Path, work: Path) -> dict:
    src = _source(name, case, cache)
    if src is None:
        return {"case": name, "skipped": "source not present"}
    ws = Workspace(work / name)
    cfg = load_recipe(case["recipe"], sets)
    ingest.run(ws, cfg, src, log=lambda m: None)
    t0 = time.perf_counter()
    res = slam.run(ws, cfg, force=True, log=print)
    wall = time.perf_counter() - t0
    t_est, p_est = read_tum(ws.artifact("slam", "trajectory"))
    gt = [(f.timestamp, f.pose_gt) for f in ScanReader(ws.artifact("ingest", "scan"))
          if f.pose_gt is not None]
    import numpy as np

    err = ate(t_est, p_est, np.array([g[0] for g in gt]), np.stack([g[1] for g in gt]))
    s = res.summary
    return {
        "case": name, "recipe": case["recipe"], "overrides": sets, "frames": res.frames,
        "ate_rmse_cm": round(err.rmse * 100, 3), "ate_max_cm": round(err.max * 100, 3),
        "fps": round(res.frames / wall, 3), "wall_s": round(wall, 1),
        "track_ms_per_iter": s.get("track_ms_per_iter"), "map_ms_per_iter": s.get("map_ms_per_iter"),
        "voxels": s.get("voxels"), "model_mb": s.get("model_mb"), "pixeldb_mb": s.get("pixeldb_mb"),
        "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
    }


def _table(rows: list[dict]) -> str:
    cols = ["case", "frames", "ate_rmse_cm", "fps", "track_ms_per_iter", "map_ms_per_iter",
            "voxels", "model_mb", "peak_rss_mb"]
    out = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in rows:
        out.append("| " + " | ".join(str(r.get(c, r.get("skipped", ""))) for c in cols) + " |")
    return "\n".join(out) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="60 frames at 320x240")
    ap.add_argument("--case", action="append", help="run only these cases (repeatable)")
    ap.add_argument("--set", dest="sets", action="append", default=[], help="config override")
    ap.add_argument("--out", type=Path, default=HERE / "results")
    ap.add_argument("--keep", action="store_true", help="keep the workspaces in bench/work")
    args = ap.parse_args()
    cases = _cases(args.quick)
    names = args.case or list(cases)
    work = HERE / "work"
    rows = []
    for name in names:
        rows.append(run_case(name, cases[name], args.sets, HERE / "cache", work))
        print(json.dumps(rows[-1]), flush=True)
    if not args.keep:
        shutil.rmtree(work, ignore_errors=True)
    stamp = time.strftime("%Y-%m-%d")
    args.out.mkdir(parents=True, exist_ok=True)
    tag = "-quick" if args.quick else ""
    tag += "".join(f"-{n}" for n in names) if args.case else ""
    base = args.out / f"slam{tag}-{stamp}-{platform.node()}"
    report = {"benchmark": "slam", "date": stamp, "host": platform.node(), "quick": args.quick,
              "results": rows}
    base.with_suffix(".json").write_text(json.dumps(report, indent=2) + "\n")
    base.with_suffix(".md").write_text(_table(rows))
    print(_table(rows))
    print(f"written to {base}.json / .md")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
