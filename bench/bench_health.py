"""The health measures of the SLAM loop on tiny generated scenes, clean and corrupted on purpose.

For each seed and case (clean or noisy generator output) the loop runs on the sequence as
generated and on three corrupted copies: ``swap`` (frame A exchanged with a distant frame B),
``drop`` (frames dropped, so the camera jumps) and ``blank`` (the depth of some frames zeroed).
It prints, per run, the largest loss ratio, pose jump (cm, deg) and smallest valid-depth fraction
and map hit over the frames that are not corrupted, the same over the corrupted ones, the flagged
frames and the verdict: what ``health.*`` thresholds are chosen from (README, "Scan verdict").

The README's numbers (seed 0 to choose the thresholds, seeds 1 and 2 to check them):

    python bench/bench_health.py --seeds 0 --kinds none,swap,drop,blank $LIGHT
    python bench/bench_health.py --seeds 1,2 --kinds none,swap,drop $LIGHT

with LIGHT="--set mapping.iters_first=100 --set tracking.pixels=512 --set mapping.pixels=1024
--set pixeldb.per_frame=3000 --set tracking.iters_no_velocity=40" (the settings of
tests/integration/test_scan_verdict.py).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import warnings
from pathlib import Path

import cv2
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipeline.recipes import load_recipe
from pipeline.synth.synth import SynthOptions, generate
from spslam.slam import SpSlam


def load_frames(root: Path) -> tuple[list, torch.Tensor]:
    """[(rgb, depth, gt pose)] of a generated TUM-layout scene and its K."""
    from pipeline.io.trajectory import read_tum

    _, poses = read_tum(root / "groundtruth.txt")
    rgbs, depths = sorted((root / "rgb").iterdir()), sorted((root / "depth").iterdir())
    out = []
    for i, (rp, dp) in enumerate(zip(rgbs, depths, strict=True)):
        rgb_bgr, depth_raw = cv2.imread(str(rp)), cv2.imread(str(dp), cv2.IMREAD_UNCHANGED)
        assert rgb_bgr is not None and depth_raw is not None, (rp, dp)
        rgb = rgb_bgr[..., ::-1].copy()
        depth = depth_raw.astype(np.float32) / 5000
        out.append((torch.from_numpy(rgb), torch.from_numpy(depth), torch.from_numpy(poses[i])))
    intr = json.loads((root / "intrinsics.json").read_text())
    K = torch.tensor([[intr["fx"], 0, intr["cx"]], [0, intr["fy"], intr["cy"]], [0, 0, 1.0]])
    return out, K


def corrupt(frames: list, kind: str) -> tuple[list, set[int]]:
    """(the corrupted sequence, the ids in it of the frames that are corrupted)."""
    n = len(frames)
    a, b = n // 2, n - 3
    if kind == "swap":
        seq = list(frames)
        seq[a], seq[b] = seq[b], seq[a]
        return seq, {a, b}
    if kind == "drop":
        return frames[:a] + frames[a + 8:], {a}
    if kind == "blank":
        seq = list(frames)
        for k in (a, a + 1, a + 2):
            seq[k] = (seq[k][0], torch.zeros_like(seq[k][1]), seq[k][2])
        return seq, {a, a + 1, a + 2}
    return list(frames), set()


def run(seq: list, K: torch.Tensor, w: int, h: int, sets: list[str]) -> SpSlam:
    cfg = load_recipe("synthetic", sets)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        slam = SpSlam(cfg, K, w, h)
    for rgb, depth, gt in seq:
        slam.step(rgb, depth, gt)
    return slam


def _extremes(stats: list, ids) -> dict:
    """The worst value of each measure over frames ``ids``, as [value, frame]."""
    out = {}
    for name, worst, scale in (("loss_ratio", max, 1), ("jump_m", max, 100),
                               ("jump_deg", max, 1), ("depth_fraction", min, 1),
                               ("map_hit", min, 1)):
        vals = [(getattr(stats[k], name), k) for k in ids
                if math.isfinite(getattr(stats[k], name))]
        if vals:
            v, k = worst(vals)
            out[name.replace("_m", "_cm") if name == "jump_m" else name] = [round(v * scale, 3), k]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0,1")
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--width", type=int, default=160)
    ap.add_argument("--height", type=int, default=120)
    ap.add_argument("--cases", default="clean,noisy")
    ap.add_argument("--kinds", default="none,swap,drop,blank")
    ap.add_argument("--set", action="append", default=[], dest="sets")
    args = ap.parse_args()
    torch.use_deterministic_algorithms(True)
    with tempfile.TemporaryDirectory() as tmp:
        for seed in (int(s) for s in args.seeds.split(",")):
            for case in args.cases.split(","):
                root = Path(tmp) / f"{seed}-{case}"
                generate(root, SynthOptions(frames=args.frames, width=args.width,
                                            height=args.height, seed=seed,
                                            noise=case == "noisy"))
                frames, K = load_frames(root)
                for kind in args.kinds.split(","):
                    seq, bad = corrupt(frames, kind)
                    slam = run(seq, K, args.width, args.height, args.sets)
                    good = [k for k in range(len(seq)) if k not in bad]
                    v = slam.verdict()
                    print(json.dumps({"seed": seed, "case": case, "kind": kind,
                                      "good": _extremes(slam.stats, good),
                                      "bad": _extremes(slam.stats, sorted(bad)),
                                      "flags": {s.frame: s.flags for s in slam.stats if s.flags},
                                      "verdict": v.verdict, "reason": v.reason}), flush=True)


if __name__ == "__main__":
    main()
