"""Ingest benchmark: frames per second and MCAP bytes per frame for a 640x480 sequence.

Generates a synthetic 640x480 sequence (clean), ingests it into a fresh workspace and writes the
numbers to ``bench/results/ingest-<date>-<host>.json``. Run on a quiet machine: two multi-threaded
jobs at once on 2 cores slow each by several times.
"""

from __future__ import annotations

import argparse
import json
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path

from pipeline.recipes import load_recipe
from pipeline.stages import ingest
from pipeline.synth.synth import SynthOptions, generate
from pipeline.workspace import Workspace


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench-ingest-"))
    try:
        t0 = time.perf_counter()
        generate(tmp / "scene", SynthOptions(frames=args.frames, width=640, height=480))
        t_synth = time.perf_counter() - t0
        results = {}
        for comp in ("zstd", "none"):
            ws = Workspace(tmp / f"ws-{comp}")
            cfg = load_recipe("synthetic", [f"ingest.compression={comp}"])
            t0 = time.perf_counter()
            res = ingest.run(ws, cfg, tmp / "scene", log=lambda m: None)
            dt = time.perf_counter() - t0
            raw = sum(p.stat().st_size for p in (tmp / "scene").rglob("*.png"))
            results[comp] = {
                "frames": res.frames, "seconds": round(dt, 3),
                "frames_per_s": round(res.frames / dt, 2),
                "mcap_mb_per_frame": round(res.bytes / res.frames / 1e6, 4),
                "source_png_mb_per_frame": round(raw / res.frames / 1e6, 4),
            }
        report = {"benchmark": "ingest", "date": time.strftime("%Y-%m-%d"),
                  "host": platform.node(), "resolution": "640x480",
                  "synth_seconds": round(t_synth, 2), "results": results}
        args.out.mkdir(parents=True, exist_ok=True)
        path = args.out / f"ingest-{report['date']}-{report['host']}.json"
        path.write_text(json.dumps(report, indent=2) + "\n")
        json.dump(report, sys.stdout, indent=2)
        print(f"\nwritten to {path}")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
