"""What the benchmarks share: the cases, the seed splits, their command line and where the results
go."""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import shutil
import subprocess
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable

from pipeline.recipes import load_recipe
from pipeline.stages import ingest
from pipeline.synth.synth import SynthOptions, generate
from pipeline.workspace import Workspace
from spslam.timing import SECTIONS

HERE = Path(__file__).resolve().parent
SHARED = HERE.parent.parent / "shared" / "data"


@dataclass(frozen=True)
class Split:
    """A named set of generated scenes that the generated cases (clean, noisy) run on: each entry
    is (scene seed, run seed): the scene ``synth --family FAMILY --seed <scene seed>``, the run
    ``--set seed=<run seed>``. ``tuning``: whether settings may be chosen on it."""

    name: str
    family: str
    runs: tuple[tuple[int, int], ...]
    tuning: bool
    about: str

    @property
    def scenes(self) -> set[tuple[str, int]]:
        return {(self.family, scene) for scene, _ in self.runs}


SPLITS = {s.name: s for s in (
    Split("tune", "default", ((0, 0), (0, 1), (0, 2)), True,
          "the default family's scene 0 with the run seeds the settings so far were chosen on, "
          "`--seeds 0,1,2`"),
    Split("tune-wide", "wide", ((10, 10), (11, 11), (12, 12)), True,
          "wide-family scenes 10-12, return, sweep and smooth paths, for choosing settings on "
          "varied rooms and paths"),
    Split("report", "wide", ((100, 100), (101, 101), (102, 102)), False,
          "wide-family scenes 100-102, return, sweep and smooth paths, never used to choose "
          "settings: the numbers to report"),
)}
"""The held-out protocol: choose settings on the tuning splits, report on ``report``. Their
scenes are disjoint (tests/unit/test_benchlib.py)."""


def split_note(split: Split, runs: tuple[tuple[int, int], ...]) -> str:
    """The results' statement of which split and scenes were run."""
    scenes = ", ".join(f"{split.family} {scene} (run seed {seed})" for scene, seed in runs)
    chosen = ("Settings may be chosen on these scenes." if split.tuning
              else "Settings were not chosen on these scenes.")
    return f"Split `{split.name}` ({split.about}): {scenes}. {chosen}\n\n"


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
        # the one long real recording (723 frames, fast rotation): drift, and whether the cost
        # per frame and the memory stay flat over a long scan
        "tum-rpy": {"source": SHARED / "rgbd_dataset_freiburg1_rpy", "recipe": "tum"},
    }


def source(name: str, case: dict, cache: Path) -> Path | None:
    """The case's recording: generated once into ``cache``; None when real data is absent."""
    if "source" in case:
        return case["source"] if case["source"].is_dir() else None
    path = cache / scene_dir(name, case["synth"])
    if not path.exists():
        generate(path, case["synth"])
    return path


def scene_dir(name: str, o: SynthOptions) -> str:
    """The cached scene's folder name: ``clean-300-640x480`` for the default family's scene 0
    (the name it had before splits), ``clean-wide100-300-640x480`` for another."""
    scene = "" if (o.family, o.seed) == ("default", 0) else f"-{o.family}{o.seed}"
    return f"{name}{scene}-{o.frames}-{o.width}x{o.height}"


def ingested(name: str, case: dict, sets: list[str], cache: Path, work: Path):
    """``(workspace, config)`` of the case ingested into ``work / name`` with the overrides, or
    None when its real data is absent."""
    src = source(name, case, cache)
    if src is None:
        return None
    ws = Workspace(work / name)
    cfg = load_recipe(case["recipe"], sets)
    ingest.run(ws, cfg, src, log=lambda m: None)
    return ws, cfg


def markdown_table(rows: list[dict], cols: list[str],
                   cell: Callable[[str, object], object] = lambda c, v: v) -> str:
    """A Markdown table of ``rows`` in the columns ``cols``: a row without a column shows its
    ``skipped`` reason there; ``cell(column, value)`` formats a value first (lists are then
    joined by spaces)."""
    out = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in rows:
        cells = []
        for c in cols:
            v = cell(c, r.get(c, r.get("skipped", "")))
            cells.append(" ".join(map(str, v)) if isinstance(v, list) else str(v))
        out.append("| " + " | ".join(cells) + " |")
    return "\n".join(out) + "\n"


def verdict_fields(health: dict | None) -> dict:
    """A run's scan verdict (the slam stage's ``health`` summary) as result fields: ``verdict``
    and ``flagged``, the flagged frames per reason ("loss_spike 12"), beside the run's ATE so
    the benchmark shows whether the verdict without ground truth matches the one with it."""
    if not health:
        return {}
    counts = health.get("counts") or {}
    return {"verdict": health.get("verdict"),
            "flagged": ", ".join(f"{r} {c}" for r, c in counts.items()) or "none"}


def profile_table(rows: list[dict]) -> str:
    """Where the slam stage's time went: ms per frame by section, and ms per frame per hundred
    frames (flat cost over a long scan)."""
    done = [r for r in rows if r.get("profile_ms_per_frame")]
    if not done:
        return ""
    seen = {k for r in done for k in r["profile_ms_per_frame"]}
    names = [n for n in SECTIONS if n in seen] + sorted(seen - set(SECTIONS))
    out = ["", "slam stage profile, ms per frame:", "",
           "| case | seed | steady fps | " + " | ".join(names) + " | ms/frame per 100 frames |",
           "|" + "---|" * (len(names) + 4)]
    for r in done:
        prof = r["profile_ms_per_frame"]
        out.append(f"| {r['case']} | {r.get('seed', '')} | {r.get('steady_fps')} | "
                   + " | ".join(str(prof.get(n, "")) for n in names)
                   + f" | {' '.join(map(str, r.get('frame_ms_per_hundred') or []))} |")
    return "\n".join(out) + "\n"


def _seed_list(text: str) -> list[int]:
    try:
        seeds = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--seeds wants comma-separated integers, got '{text}'") from None
    if not seeds:
        raise argparse.ArgumentTypeError("--seeds is empty")
    return seeds


def summarise(name: str, runs: list[dict]) -> dict:
    """Mean and sample standard deviation over the seeds of every numeric field of the runs
    (``<key>`` the mean, ``<key>_std`` the spread); skipped runs are left out."""
    done = [r for r in runs if "skipped" not in r]
    out: dict = {"case": f"{name} (mean of {len(done)})", "seeds": [r.get("seed") for r in done]}
    if any("scene" in r for r in done):
        out["scenes"] = [r.get("scene") for r in done]
    if not done:
        return {**out, "skipped": "no run"}
    for key, value in done[0].items():
        if key == "seed" or isinstance(value, bool) or not isinstance(value, (int, float)):
            continue
        vals = [r[key] for r in done if isinstance(r.get(key), (int, float))]
        if len(vals) != len(done):
            continue
        mean = sum(vals) / len(vals)
        var = sum((v - mean) ** 2 for v in vals) / (len(vals) - 1) if len(vals) > 1 else 0.0
        out[key], out[f"{key}_std"] = round(mean, 3), round(var ** 0.5, 3)
    return out


def result_tag(quick: bool, cases: list[str], seeds: list[int], sets: list[str],
               split: str | None = None) -> str:
    """The results file's suffix: what was asked for, so runs with other options do not
    overwrite each other (``-quick-report-clean-seeds0_1-mapping.lr.pose0.0005``)."""
    tag = "-quick" if quick else ""
    tag += f"-{split}" if split else ""
    tag += "".join(f"-{n}" for n in cases)
    tag += f"-seeds{'_'.join(map(str, seeds))}" if seeds else ""
    tag += "".join("-" + re.sub(r"[^A-Za-z0-9._]+", "", s) for s in sets)
    return tag


def result_file(base: Path, ext: str) -> Path:
    """``base`` + ``ext``: the tag's dots (``-mapping.lr.pose0.0005``) are not a suffix to replace
    (``Path.with_suffix`` would cut the name at the last one)."""
    return base.with_name(base.name + ext)


def bench_parser(doc: str, split: bool = False) -> argparse.ArgumentParser:
    """The options every benchmark shares (a benchmark may add its own); ``split``: the
    held-out protocol's ``--split`` too."""
    ap = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="60 frames at 320x240")
    ap.add_argument("--case", action="append", help="run only these cases (repeatable)")
    ap.add_argument("--set", dest="sets", action="append", default=[], help="config override")
    ap.add_argument("--out", type=Path, default=HERE / "results")
    ap.add_argument("--keep", action="store_true", help="keep the workspaces in bench/work")
    ap.add_argument("--seeds", type=_seed_list, default=None,
                    help="comma-separated seeds: every case runs once per seed (`--set seed=S`) "
                         "and a mean +- std row follows; a single run's ATE varies by about "
                         "0.1 cm between seeds on the 300-frame scenes. With --split: only the "
                         "split's runs with these run seeds")
    if not split:
        return ap
    ap.add_argument("--split", choices=list(SPLITS), default=None,
                    help="run the generated cases on a split's scenes (one run each, a mean +- "
                         "std row after them; real-data cases run once): "
                         + "; ".join(f"{s.name}: {s.about}" for s in SPLITS.values()))
    return ap


def split_runs_of(ap: argparse.ArgumentParser, args) -> tuple[Split | None, tuple]:
    """The split asked for and its (scene seed, run seed) runs, narrowed by ``--seeds``."""
    if args.split is None:
        return None, ()
    split = SPLITS[args.split]
    if not args.seeds:
        return split, split.runs
    unknown = sorted(set(args.seeds) - {seed for _, seed in split.runs})
    if unknown:
        ap.error(f"--seeds {unknown} are not run seeds of split {split.name} "
                 f"({[seed for _, seed in split.runs]})")
    return split, tuple(r for r in split.runs if r[1] in args.seeds)


def case_runs(case: dict, split: Split | None, runs: tuple,
              seeds: list[int] | None) -> list[tuple[dict, int | None, str | None]]:
    """(case, run seed or None, scene label or None) of every run of one case: a generated case
    once per split run (its scene drawn from the split's family and scene seed), a real-data case
    once under a split; without one, once per ``--seeds`` seed (or once)."""
    if split is not None and "synth" in case:
        return [({**case, "synth": replace(case["synth"], family=split.family, seed=scene)}, seed,
                 f"{split.family}/{scene}") for scene, seed in runs]
    if split is not None:
        return [(case, None, None)]
    each: list[int | None] = list(seeds) if seeds else [None]
    return [(case, seed, None) for seed in each]


def machine() -> dict:
    """The CPU model (from /proc/cpuinfo where there is one) and the cores this process sees:
    timings compare only on one machine kind."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cpu": cpu, "cores": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
            else os.cpu_count()}


def code_revision() -> str:
    """This checkout's commit (short), with ``+dirty`` where tracked files differ from it;
    ``unknown`` outside a git checkout."""
    try:
        rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=HERE, text=True,
                             capture_output=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                               cwd=HERE, text=True, capture_output=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return rev + ("+dirty" if dirty.strip() else "")


def write_results(out: Path, prefix: str, benchmark: str, tag: str, rows: list[dict],
                  table: Callable[[list[dict]], str], **extra) -> Path:
    """Write ``<prefix><date>-<host><tag>.json`` (the rows, with ``extra`` fields) and ``.md``
    (``table(rows)``) into ``out``; return the common base path."""
    stamp = time.strftime("%Y-%m-%d")
    out.mkdir(parents=True, exist_ok=True)
    base = out / f"{prefix}{stamp}-{platform.node()}{tag}"
    m = machine()
    taken = {"finished_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "machine": m,
             "code": code_revision()}
    report = {"benchmark": benchmark, "date": stamp, "host": platform.node(), **extra, **taken,
              "results": rows}
    result_file(base, ".json").write_text(json.dumps(report, indent=2) + "\n")
    when = f"{extra['started_utc']} to " if "started_utc" in extra else "finished "
    result_file(base, ".md").write_text(
        table(rows).rstrip("\n") + f"\n\nTaken {when}{taken['finished_utc']} on {m['cpu']} "
        f"({m['cores']} cores), code {taken['code']}.\n")
    print(table(rows))
    print(f"written to {base}.json / .md")
    return base


def bench_main(doc: str, benchmark: str, prefix: str,
               run_case: Callable[[str, dict, list, Path, Path], dict],
               table: Callable[[list[dict]], str]) -> int:
    """Parse the shared options, run the chosen cases and write ``<prefix><date>-<host>.json``
    and ``.md`` into the results folder."""
    ap = bench_parser(doc, split=True)
    args = ap.parse_args()
    started = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    split, split_runs = split_runs_of(ap, args)
    all_cases = cases(args.quick)
    names = args.case or list(all_cases)
    work = HERE / "work" / benchmark
    rows = []
    for name in names:
        runs = []
        for case, seed, scene in case_runs(all_cases[name], split, split_runs, args.seeds):
            sets = args.sets if seed is None else [*args.sets, f"seed={seed}"]
            into = work if seed is None else work / f"seed{seed}"  # --keep keeps every seed's
            row = run_case(name, case, sets, HERE / "cache", into)
            if seed is not None:
                row["seed"] = seed
            if scene is not None:
                row["scene"] = scene
            runs.append(row)
            print(json.dumps(row), flush=True)
        rows += runs
        if len(runs) > 1:
            rows.append(summarise(name, runs))
            print(json.dumps(rows[-1]), flush=True)
    if not args.keep:
        shutil.rmtree(work, ignore_errors=True)
    tag = result_tag(args.quick, args.case or [], args.seeds or [], args.sets, args.split)
    extra: dict = {"quick": args.quick, "started_utc": started}
    note = ""
    if split is not None:
        extra["split"] = {"name": split.name, "family": split.family, "tuning": split.tuning,
                          "runs": [list(r) for r in split_runs], "about": split.about}
        note = split_note(split, split_runs)
    write_results(args.out, prefix, benchmark, tag, rows, lambda r: note + table(r), **extra)
    return 0
