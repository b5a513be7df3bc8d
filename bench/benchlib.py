"""What the benchmarks share: the cases, their command line and where the results go."""

from __future__ import annotations

import argparse
import json
import platform
import shutil
import time
from pathlib import Path
from typing import Callable

from pipeline.synth import SynthOptions, generate

HERE = Path(__file__).resolve().parent
SHARED = HERE.parent.parent / "shared" / "data"


def cases(quick: bool) -> dict[str, dict]:
    """The benchmark cases: generated clean and noisy scenes, and real data when present."""
    n, w, h = (60, 320, 240) if quick else (300, 640, 480)
    return {
        "clean": {"synth": SynthOptions(frames=n, width=w, height=h, noise=False),
                  "recipe": "synthetic"},
        "noisy": {"synth": SynthOptions(frames=n, width=w, height=h, noise=True),
                  "recipe": "synthetic"},
        "7scenes-redkitchen": {"source": SHARED / "7scenes-redkitchen-150-199",
                               "recipe": "7scenes"},
    }


def source(name: str, case: dict, cache: Path) -> Path | None:
    """The case's recording: generated once into ``cache``; None when real data is absent."""
    if "source" in case:
        return case["source"] if case["source"].is_dir() else None
    o = case["synth"]
    path = cache / f"{name}-{o.frames}-{o.width}x{o.height}"
    if not path.exists():
        generate(path, o)
    return path


def bench_main(doc: str, benchmark: str, prefix: str,
               run_case: Callable[[str, dict, list, Path, Path], dict],
               table: Callable[[list[dict]], str]) -> int:
    """Parse the shared options, run the chosen cases and write ``<prefix><date>-<host>.json``
    and ``.md`` into the results folder."""
    ap = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="60 frames at 320x240")
    ap.add_argument("--case", action="append", help="run only these cases (repeatable)")
    ap.add_argument("--set", dest="sets", action="append", default=[], help="config override")
    ap.add_argument("--out", type=Path, default=HERE / "results")
    ap.add_argument("--keep", action="store_true", help="keep the workspaces in bench/work")
    args = ap.parse_args()
    all_cases = cases(args.quick)
    names = args.case or list(all_cases)
    work = HERE / "work" / benchmark
    rows = []
    for name in names:
        rows.append(run_case(name, all_cases[name], args.sets, HERE / "cache", work))
        print(json.dumps(rows[-1]), flush=True)
    if not args.keep:
        shutil.rmtree(work, ignore_errors=True)
    stamp = time.strftime("%Y-%m-%d")
    tag = "-quick" if args.quick else ""
    tag += "".join(f"-{n}" for n in names) if args.case else ""
    args.out.mkdir(parents=True, exist_ok=True)
    base = args.out / f"{prefix}{stamp}-{platform.node()}{tag}"
    report = {"benchmark": benchmark, "date": stamp, "host": platform.node(),
              "quick": args.quick, "results": rows}
    base.with_suffix(".json").write_text(json.dumps(report, indent=2) + "\n")
    base.with_suffix(".md").write_text(table(rows))
    print(table(rows))
    print(f"written to {base}.json / .md")
    return 0
