"""Scene-priors ablation: how fast mapping converges with encoder-initialised voxel embeddings.

On a generated noisy scene (60 frames at 320x240 by default), map with the ground-truth poses
(``tracking.enabled=false``) under five settings:

- ``encoder``: the shipped pretrained point encoder initialises and fuses the embeddings (the
  paper; ``volume.fusion=true``, which the recipes leave off), and the geometry decoder starts
  from the decoder pretrained with it (``encoder.init_decoder``, the default);
- ``random``: the same volume (same corners) with seeded N(0, 0.01) embeddings
  (``encoder.init=normal``) and a seeded random decoder;
- ``fusion-off``: the encoder, but already allocated corners (dilation-band corners included) are
  never updated (``volume.fusion=false``);
- ``random, xyz decoder``: random init with a decoder that also sees the world coordinates
  (``decoder.point_input=world``; the default ``none`` is what the pretrained decoder takes), in
  case random init is better off with them: the verdict compares the encoder with the better of
  the two random settings;
- ``encoder, random decoder``: the encoder's codes but a seeded random decoder
  (``encoder.init_decoder=false``): what the pretrained decoder adds.

For each, the first frame is mapped with the recipe's ``mapping.iters_first`` iterations (the same
state for every iteration count; the encoder and fusion-off settings share it, as fusion only
acts from the second frame), then every ``mapping.every``-th frame with N = 1, 2, 5, 10, 20
iterations. The mesh (marching cubes, culled to the cameras with the depth test, cleaned: the mesh
stage's steps) is compared with the generated ground-truth mesh (culled to what the cameras saw):
F1 at 5 cm on 100 000 points per mesh. Results go to ``bench/results/priors-<date>.json``,
``.md`` and ``.png``. Run on a quiet machine; F1 does not depend on the timing.

    python bench/bench_priors.py                    # about 10 min on 2 cores
    python bench/bench_priors.py --iters 1 5 --frames 20
"""

from __future__ import annotations

import argparse
import copy
import json
import shutil
import time
from pathlib import Path

import numpy as np
import torch

from pipeline.io.mcap_io import ScanReader
from pipeline.recipes import load_recipe
from pipeline.report.report import plot_curves
from pipeline.stages import ingest
from pipeline.stages import slam as slam_stage
from pipeline.synth.synth import SynthOptions, generate
from pipeline.workspace import Workspace
from spslam.meshing import clean_mesh, cull_mesh, extract_mesh, submesh
from spslam.recon_metrics import cull_to_cameras, reconstruction_metrics
from spslam.slam import SpSlam

HERE = Path(__file__).resolve().parent
SETTINGS = {"encoder": ["volume.fusion=true"], "random": ["encoder.init=normal"],
            "fusion-off": ["volume.fusion=false"],
            "random, xyz decoder": ["encoder.init=normal", "decoder.point_input=world"],
            "encoder, random decoder": ["volume.fusion=true", "encoder.init_decoder=false"]}
FIRST_STATE = {"encoder": "encoder", "random": "random", "fusion-off": "encoder",
               "random, xyz decoder": "random, xyz decoder",
               "encoder, random decoder": "encoder, random decoder"}
BASELINES = ("random", "random, xyz decoder")
"""The random-init settings; the verdict compares the encoder with the best of them."""
"""Which first-frame state each setting starts from (fusion acts from the second frame on)."""


def _frames(opts: SynthOptions, cache: Path, work: Path) -> tuple[list, ScanReader, Path]:
    src = cache / f"priors-noisy-{opts.frames}-{opts.width}x{opts.height}"
    if not src.exists():
        generate(src, opts)
    ws = Workspace(work / "scan")
    ingest.run(ws, load_recipe("synthetic"), src, log=lambda m: None)
    reader = ScanReader(ws.artifact("ingest", "scan"))
    frames = [(torch.from_numpy(f.rgb.copy()), torch.from_numpy(f.depth.copy()),
               torch.from_numpy(f.pose_gt)) for f in reader]
    return frames, reader, src / "mesh.ply"


def _f1(slam: SpSlam, frames: list, cfg, gt_culled) -> dict:
    m = cfg.mesh
    v, f, c = extract_mesh(slam.field, step=m.step, block_voxels=m.block_voxels)
    if len(f) == 0:
        return {"f1_pct": 0.0, "precision_pct": 0.0, "recall_pct": 0.0, "faces": 0}
    poses = np.stack([p.numpy() for _, _, p in frames])
    depth = [d.numpy() for _, d, _ in frames]
    keep = cull_mesh(v, f, poses, slam.K.numpy(), slam.width, slam.height, depth_maps=depth,
                     rule=m.cull, tolerance=m.tolerance)
    v, f, c = submesh(v, f, keep, c)
    v, f, c, _ = clean_mesh(v, f, c, min_component_faces=m.min_component_faces)
    if len(f) == 0:
        return {"f1_pct": 0.0, "precision_pct": 0.0, "recall_pct": 0.0, "faces": 0}
    r = reconstruction_metrics((v, f), gt_culled, n=cfg.eval.recon_points,
                               threshold=cfg.eval.threshold, seed=cfg.seed)
    return {"f1_pct": round(r.f1_pct, 2), "precision_pct": round(r.precision_pct, 2),
            "recall_pct": round(r.recall_pct, 2), "faces": int(len(f))}


def _first_states(frames: list, base: list[str], K, w: int, h: int) -> dict:
    out = {}
    for name in sorted(set(FIRST_STATE.values())):
        cfg = load_recipe("synthetic", base + SETTINGS[name])
        slam = SpSlam(cfg, K, w, h)
        t0 = time.perf_counter()
        slam.step(*frames[0])
        out[name] = (slam.state_dict(), time.perf_counter() - t0)
        print(f"first frame ({name}): {out[name][1]:.0f} s", flush=True)
    return out


def run_case(setting: str, iters: int, frames: list, first: dict, base: list[str], K, w, h,
             gt_culled) -> dict:
    cfg = load_recipe("synthetic", base + SETTINGS[setting] + [f"mapping.iters={iters}"])
    slam = SpSlam(cfg, K, w, h)
    slam.load_state_dict(copy.deepcopy(first[FIRST_STATE[setting]][0]))
    t0 = time.perf_counter()
    for rgb, depth, pose in frames[1:]:
        slam.step(rgb, depth, pose)
    wall = time.perf_counter() - t0
    row = {"setting": setting, "iters": iters, **_f1(slam, frames, cfg, gt_culled),
           "map_s": round(wall, 1), "voxels": slam.field.volume.num_voxels}
    print(json.dumps(row), flush=True)
    return row


def _table(rows: list[dict], iters: list[int]) -> str:
    head = "| setting | " + " | ".join(f"F1 @ {n} it" for n in iters) + " |"
    out = [head, "|---|" + "---|" * len(iters)]
    for s in SETTINGS:
        by = {r["iters"]: r for r in rows if r["setting"] == s}
        out.append(f"| {s} | " + " | ".join(f"{by[n]['f1_pct']:.2f}" if n in by else ""
                                           for n in iters) + " |")
    return "\n".join(out) + "\n"


def _verdict(rows: list[dict]) -> dict:
    """At how many iterations the encoder first reaches the best random init's F1 at its most
    iterations (the best of the :data:`BASELINES`)."""
    most = max((r["iters"] for r in rows if r["setting"] in BASELINES), default=None)
    rand = [r for r in rows if r["setting"] in BASELINES and r["iters"] == most]
    enc = sorted((r for r in rows if r["setting"] == "encoder"), key=lambda r: r["iters"])
    if not rand or not enc:
        return {}
    best = max(rand, key=lambda r: r["f1_pct"])
    target = best["f1_pct"]
    hit = next((r["iters"] for r in enc if r["f1_pct"] >= target), None)
    return {"random_f1_at_max_iters": target, "random_max_iters": most,
            "random_setting": best["setting"], "encoder_iters_to_reach_it": hit,
            "encoder_reaches_it_within_5": hit is not None and hit <= 5}


def _write(out: Path, report: dict, iters: list[int]) -> Path:
    out.mkdir(parents=True, exist_ok=True)
    base = out / f"priors-{report['date']}"
    base.with_suffix(".json").write_text(json.dumps(report, indent=2) + "\n")
    rows = report["results"]
    series = {s: ([r["iters"] for r in rows if r["setting"] == s],
                  [r["f1_pct"] for r in rows if r["setting"] == s]) for s in SETTINGS}
    plot_curves(base.with_suffix(".png"), series, "mapping iterations per mapping step [1]",
                "F1 at 5 cm [%]", "Scene-priors ablation (noisy generated scene, GT poses)",
                logx=True)
    v = report["verdict"]
    md = [f"# Scene-priors ablation, {report['date']}", "", report["protocol"], "",
          _table(rows, iters), f"The best random init ({v.get('random_setting')}) reaches F1 "
          f"{v.get('random_f1_at_max_iters')} % at "
          f"{v.get('random_max_iters')} iterations; the encoder reaches it at "
          f"{v.get('encoder_iters_to_reach_it')} iterations.", ""]
    base.with_suffix(".md").write_text("\n".join(md) + "\n")
    return base


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=240)
    ap.add_argument("--iters", type=int, nargs="+", default=[1, 2, 5, 10, 20])
    ap.add_argument("--set", dest="sets", action="append", default=[], help="config override")
    ap.add_argument("--out", type=Path, default=HERE / "results")
    ap.add_argument("--threads", type=int, default=2, help="torch threads")
    args = ap.parse_args()
    base = ["tracking.enabled=false"] + args.sets
    torch.set_num_threads(args.threads)
    torch.use_deterministic_algorithms(True, warn_only=True)
    opts = SynthOptions(frames=args.frames, width=args.width, height=args.height, noise=True)
    work = HERE / "work" / "priors"
    shutil.rmtree(work, ignore_errors=True)
    t0 = time.perf_counter()
    frames, reader, gt_path = _frames(opts, HERE / "cache", work)
    info = reader.info
    K = torch.tensor(info.K, dtype=torch.float32)
    poses = np.stack([p.numpy() for _, _, p in frames])
    gt_culled = cull_to_cameras(_read_mesh(gt_path), poses, info.K, info.width, info.height,
                                [d.numpy() for _, d, _ in frames], 0.03)
    first = _first_states(frames, base, K, info.width, info.height)
    rows = [run_case(s, n, frames, first, base, K, info.width, info.height, gt_culled)
            for s in SETTINGS for n in args.iters]
    cfg = load_recipe("synthetic", base)
    report = {"benchmark": "priors", "date": time.strftime("%Y-%m-%d"),
              "scene": {"frames": opts.frames, "width": opts.width, "height": opts.height,
                        "noise": True, "seed": opts.seed},
              "protocol": (f"Generated noisy scene ({opts.frames} frames, {opts.width}x"
                           f"{opts.height}), ground-truth poses, recipe 'synthetic' + {base}; "
                           f"first frame mapped with {cfg.mapping.iters_first} iterations, then "
                           f"every {cfg.mapping.every} frames with N iterations. F1 at "
                           f"{cfg.eval.threshold * 100:g} cm, {cfg.eval.recon_points} points per "
                           f"mesh, ground truth culled to the cameras (depth test 3 cm)."),
              "encoder_sha256": slam_stage.stage_config(cfg)["encoder_sha256"],
              "first_frame_s": {k: round(v[1], 1) for k, v in first.items()},
              "threads": args.threads, "results": rows, "verdict": _verdict(rows),
              "wall_s": round(time.perf_counter() - t0, 1)}
    out = _write(args.out, report, args.iters)
    shutil.rmtree(work, ignore_errors=True)
    print(_table(rows, args.iters))
    print(json.dumps(report["verdict"]))
    print(f"written to {out}.json / .md / .png")
    return 0


def _read_mesh(path: Path):
    import trimesh

    return trimesh.load(path, process=False, force="mesh")


if __name__ == "__main__":
    raise SystemExit(main())
