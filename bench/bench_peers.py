"""Open3D peer benchmark (`make bench-peers`): Open3D's own RGB-D odometry and dense SLAM on
the frames the pipeline sees, with the pipeline's ATE protocol.

For each case the recording is ingested with the pipeline's own ingest stage (into ``work/peers/``
beside this script), so the frames, their association and the ground truth are those of the
pipeline's benchmarks; every Open3D mode (``bench/o3d_peers.py``) then tracks all of the scan's
frames on the CPU, and its trajectory is scored like the eval stage scores ours: ATE RMSE after
timestamp association and the recipe's alignment (``eval.align``, rigid SE(3) by default), against
the frames that carry a ground-truth pose. Per mode: ATE RMSE and max (cm), failed frames, the
seconds spent in Open3D's work (reading the scan left out) and frames per second.
Results go to ``bench/results/peers-<date>-<host>.json`` and a Markdown table beside it.

Cases: ``tum-rpy`` (TUM fr1/rpy from ``../shared/data``, skipped when absent), and ``noisy`` and
``clean``, the generated 300-frame 640x480 scenes of ``bench/bench_pipeline.py`` (the same cache
under ``bench/cache/``). ``--split`` runs them on a split's scenes (``benchlib.SPLITS``;
`make bench` gives the pipeline benchmark's split, so both tables are on the same scenes);
without it ``--seeds`` picks default-family scenes by seed (Open3D draws no random numbers, so a
seed is a scene, not a rerun; seed 0 is the ``tune`` split's scene); real recordings run once.
``--source DIR --recipe R`` runs on any recording the pipeline reads.

Depth enters Open3D as float32 metres with ``depth_scale = 1.0``, clipped at ``--depth-max``
(4 m by default: 99 % of fr1/rpy's valid depth and all of the generated scenes' lie within it;
Open3D's own defaults are 4 m for the legacy odometry and 3 m for the tensor API). The
frame-to-frame modes start each frame from the identity, as Open3D's reconstruction system does;
``--init velocity`` starts them from the previous frame's motion instead.

Run on a quiet machine: two multi-threaded jobs at once on 2 cores slow each by several times.

    python bench/bench_peers.py --case tum-rpy                 # all frames, every mode
    python bench/bench_peers.py --split report --case noisy    # the held-out generated scenes
    python bench/bench_peers.py --case noisy --seeds 0,1,2 --frames 100
    python bench/bench_peers.py --modes legacy-hybrid,t-dense-slam
    python bench/bench_peers.py --case tum-rpy --init velocity --modes legacy-hybrid,t-hybrid
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import sys
import time
from pathlib import Path

# this checkout's pipeline and spslam, and the benchmarks' helpers, first on the path
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np
import open3d as o3d
from benchlib import (
    HERE,
    bench_parser,
    cases,
    ingested,
    result_tag,
    split_note,
    split_runs_of,
    summarise,
    write_results,
)
from o3d_peers import DENSE_SLAM, INITS, MODES, Camera, PeerRun, run_mode

from pipeline.io.mcap_io import ScanReader
from pipeline.workspace import Workspace
from spslam.config import EvalConfig
from spslam.traj_metrics import ate

DEFAULT_CASES = ("tum-rpy", "noisy", "clean")
COLUMNS = [("case", "case"), ("scene", "scene"), ("mode", "mode"), ("frames", "frames"),
           ("ATE cm", "ate_rmse_cm"), ("ATE sd", "ate_rmse_cm_std"), ("ATE max cm", "ate_max_cm"),
           ("failures", "failures"), ("fps", "fps")]


def score(run: PeerRun, gt: dict[int, np.ndarray], o: EvalConfig) -> dict:
    """The run's row: ATE against the ground-truth poses ``gt`` (frame index -> camera-to-world)
    with the eval stage's association and alignment, failures, speed."""
    frames = len(run.poses)
    at = {i: k for k, i in enumerate(run.indices)}
    have = sorted(i for i in gt if i in at)
    t_gt = np.array([run.stamps[at[i]] for i in have], float)
    p_gt = np.stack([gt[i] for i in have]) if have else np.zeros((0, 4, 4))
    row: dict = {"mode": run.mode, "frames": frames, "failures": run.failures,
                 "wall_s": round(run.seconds, 2),
                 "fps": round(frames / run.seconds, 2) if run.seconds > 0 else None}
    if len(t_gt) == 0:
        return {**row, "ate_rmse_cm": None, "ate_max_cm": None, "note": "no ground truth"}
    try:
        a = ate(np.array(run.stamps), np.stack(run.poses), t_gt, p_gt, max_diff=o.max_time_diff,
                align=o.align)
    except ValueError as e:  # a non-finite pose, or nothing to associate
        return {**row, "ate_rmse_cm": None, "ate_max_cm": None, "note": str(e)}
    return {**row, "ate_rmse_cm": round(100 * a.rmse, 3), "ate_max_cm": round(100 * a.max, 3),
            "matched": a.matched}


def measure(ws: Workspace, o: EvalConfig, modes: list[str], depth_max: float,
            label: str = "", init: str = "identity") -> list[dict]:
    """Every mode over the ingested scan of ``ws``: one row per mode."""
    reader = ScanReader(ws.artifact("ingest", "scan"))
    info = reader.info
    cam = Camera(K=info.K, width=info.width, height=info.height, depth_max=depth_max, init=init)
    gt = reader.gt_poses()
    rows = []
    for mode in modes:
        run = run_mode(mode, cam, iter(reader), len(reader), label=label)
        row = score(run, gt, o)
        print(f"peers: {label}{mode}: ATE {row['ate_rmse_cm']} cm (max {row['ate_max_cm']}), "
              f"{row['failures']} failed, {row['fps']} fps", file=sys.stderr, flush=True)
        rows.append(row)
    return rows


def run_case(name: str, case: dict, sets: list[str], cache: Path, work: Path,
             modes: list[str], depth_max: float, seed: int | None = None,
             init: str = "identity", family: str = "default") -> list[dict]:
    """The case ingested into ``work`` (a generated one: scene ``seed`` of ``family``), then every
    mode over it; one row per mode, or one ``skipped`` row when its recording is absent."""
    head: dict = {"case": name}
    key = name
    if seed is not None and "synth" in case:
        case = {**case, "synth": dataclasses.replace(case["synth"], family=family, seed=seed)}
        head["scene"] = f"{family}/{seed}"
        if (family, seed) != ("default", 0):  # the pipeline bench's default scene keeps its name
            key = f"{name}-{'' if family == 'default' else family}seed{seed}"
    got = ingested(key, case, sets, cache, work)
    if got is None:
        why = f"recording not present at {os.path.relpath(case['source'], HERE.parent)}"
        print(f"peers: {name}: skipped: {why}", file=sys.stderr, flush=True)
        return [{**head, "skipped": why}]
    ws, cfg = got
    label = f"{name} {head['scene']}: " if "scene" in head else f"{name}: "
    return [{**head, **row} for row in measure(ws, cfg.eval, modes, depth_max, label, init)]


def mode_means(name: str, runs: list[dict], modes: list[str]) -> list[dict]:
    """Per mode, the mean +- std over the seeds' runs (:func:`benchlib.summarise`)."""
    out = []
    for mode in modes:
        mine = [r for r in runs if r.get("mode") == mode]
        if len(mine) > 1:
            out.append({**summarise(name, mine), "mode": mode})
    return out


def table(rows: list[dict], settings: dict, note: str = "") -> str:
    """The Markdown results: the split's note, the settings, then one row per case, scene and
    mode."""
    out = [f"{note}Open3D {settings['open3d']} peer on the CPU; depth float32 metres, "
           f"depth_scale 1.0, depth_max {settings['depth_max_m']} m; frame-to-frame initial guess: "
           f"{settings['init']}; ATE: {settings['ate']}; fps: "
           f"{settings['timing']}; dense SLAM: {settings['dense_slam']}.", "",
           "| " + " | ".join(h for h, _ in COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    for r in rows:
        if "skipped" in r:
            out.append(f"| {r['case']} | | skipped: {r['skipped']} |" + " |" * (len(COLUMNS) - 3))
            continue
        out.append("| " + " | ".join("" if r.get(k) is None else str(r[k]) for _, k in COLUMNS)
                   + " |")
    return "\n".join(out) + "\n"


def _parser() -> argparse.ArgumentParser:
    ap = bench_parser(__doc__, split=True)
    ap.add_argument("--frames", type=int, default=None, help="only the first N frames")
    ap.add_argument("--modes", default=",".join(MODES),
                    help=f"comma-separated modes (default all: {','.join(MODES)})")
    ap.add_argument("--depth-max", type=float, default=4.0, help="Open3D's depth cut, metres")
    ap.add_argument("--init", choices=INITS, default="identity",
                    help="the frame-to-frame modes' initial guess: identity (Open3D's) or the "
                         "previous frame's motion")
    ap.add_argument("--source", type=Path, help="a recording to run on instead of the cases")
    ap.add_argument("--recipe", default="base", help="the recipe --source is ingested with")
    ap.add_argument("--work", type=Path, default=HERE / "work" / "peers",
                    help="where the workspaces go")
    ap.add_argument("--cache", type=Path, default=HERE / "cache", help="generated scenes")
    return ap


def _options(args) -> tuple[dict, list[str], list[str]]:
    """(cases to run, modes, config overrides) from the command line; exits on a bad one."""
    modes = [m for m in args.modes.split(",") if m]
    bad = [m for m in modes if m not in MODES]
    all_cases = cases(args.quick)
    if args.source is not None:
        chosen = {args.source.name: {"source": args.source.resolve(), "recipe": args.recipe}}
    else:
        names = args.case or list(DEFAULT_CASES)
        bad += [f"case {n}" for n in names if n not in all_cases]
        chosen = {n: all_cases[n] for n in names if n in all_cases}
    if bad or not modes or (args.frames is not None and args.frames < 2):
        raise SystemExit(f"bench_peers: unknown {', '.join(bad)}; modes: {', '.join(MODES)}; "
                         f"cases: {', '.join(all_cases)}" if bad else
                         "bench_peers: --modes is empty or --frames is below 2")
    sets = list(args.sets) + ([f"ingest.end={args.frames}"] if args.frames else [])
    return chosen, modes, sets


def main(argv: list[str] | None = None) -> int:
    ap = _parser()
    args = ap.parse_args(argv)
    chosen, modes, sets = _options(args)
    split, split_runs = split_runs_of(ap, args)
    started = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    rows = []
    for name, case in chosen.items():
        scenes: list[tuple[str, int | None]] = [("default", None)]
        if "synth" in case and split is not None:
            scenes = [(split.family, scene) for scene, _ in split_runs]
        elif "synth" in case and args.seeds:
            scenes = [("default", seed) for seed in args.seeds]
        runs = []
        for family, seed in scenes:
            runs += run_case(name, case, sets, args.cache, args.work, modes, args.depth_max, seed,
                             args.init, family)
        rows += runs + mode_means(name, runs, modes)
    if not args.keep:
        shutil.rmtree(args.work, ignore_errors=True)
    settings = {"open3d": o3d.__version__, "depth_max_m": args.depth_max, "modes": modes,
                "init": args.init,
                "ate": "eval's protocol (timestamp association, eval.align), frames with "
                       "ground truth", "timing": "frames / seconds in Open3D's work, reading "
                                                 "the scan left out",
                "dense_slam": ", ".join(f"{k} {v}" for k, v in DENSE_SLAM.items()),
                "frames_limit": args.frames}
    extra = [f"frames{args.frames}"] if args.frames else []
    extra += [] if modes == list(MODES) else modes
    extra += [] if args.depth_max == 4.0 else [f"depthmax{args.depth_max}"]
    extra += [] if args.init == "identity" else [f"init{args.init}"]
    tag = result_tag(args.quick, list(chosen) if args.case or args.source else [],
                     args.seeds or [], [*args.sets, *extra], split.name if split else None)
    note = split_note(split, split_runs) if split is not None else ""
    write_results(args.out, "peers-", "peers", tag, rows, lambda r: table(r, settings, note),
                  quick=args.quick, split=split.name if split else None, started_utc=started,
                  finished_utc=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                  settings=settings)
    print(json.dumps({"rows": len(rows)}), file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
