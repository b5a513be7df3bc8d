"""The health flags and the scan verdict on a generated sequence corrupted on purpose.

The loop runs a clean 20-frame 160x120 scene's first ``A`` frames once; each case goes on from
that state (a resumed run gives the numbers of an uninterrupted one) with the rest of the scene
as generated, with frame ``A`` swapped with a distant one, or with frames dropped after ``A``.
Blank depth runs through the slam and eval stages: the flags in frames.csv, the verdict in the
stage summary, eval's metrics and its report.
"""

import copy
import csv
import dataclasses
import json
import warnings

import cv2
import numpy as np
import pytest
import torch

from pipeline.io.trajectory import read_tum
from pipeline.recipes import load_recipe
from spslam.slam import SpSlam
from tests.helpers import run_cli, tiny_scene

LIGHT = ["mapping.iters_first=100", "tracking.pixels=512", "mapping.pixels=1024",
         "pixeldb.per_frame=3000", "tracking.iters_no_velocity=40"]
N, W, H, A = 20, 160, 120, 10


def _frames(scene) -> tuple[list, torch.Tensor]:
    _, poses = read_tum(scene / "groundtruth.txt")
    rgbs, depths = sorted((scene / "rgb").iterdir()), sorted((scene / "depth").iterdir())
    out = []
    for rp, dp, T in zip(rgbs, depths, poses, strict=True):
        rgb_bgr, depth_raw = cv2.imread(str(rp)), cv2.imread(str(dp), cv2.IMREAD_UNCHANGED)
        assert rgb_bgr is not None and depth_raw is not None, (rp, dp)
        rgb = rgb_bgr[..., ::-1].copy()
        depth = depth_raw.astype(np.float32) / 5000
        out.append((torch.from_numpy(rgb), torch.from_numpy(depth), torch.from_numpy(T)))
    intr = json.loads((scene / "intrinsics.json").read_text())
    K = torch.tensor([[intr["fx"], 0, intr["cx"]], [0, intr["fy"], intr["cy"]], [0, 0, 1.0]])
    return out, K


def _slam(cfg, K) -> SpSlam:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return SpSlam(cfg, K, W, H)


@pytest.fixture(scope="module")
def prefix(tmp_path_factory):
    """(frames, K, config, the loop's state after frames 0 .. A-1)."""
    frames, K = _frames(tiny_scene(tmp_path_factory.mktemp("health"), N, W, H))
    cfg = load_recipe("synthetic", LIGHT)
    slam = _slam(cfg, K)
    for rgb, depth, gt in frames[:A]:
        slam.step(rgb, depth, gt)
    return frames, K, cfg, slam.state_dict()


def _go_on(prefix, seq: list, recover: bool = True) -> SpSlam:
    """The loop resumed from the prefix state, run over ``seq[A:]`` (``recover``: with the
    default tracking.recover_ratio, else 0)."""
    _, K, cfg, state = prefix
    if not recover:
        cfg = dataclasses.replace(cfg, tracking=dataclasses.replace(cfg.tracking,
                                                                    recover_ratio=0.0))
    slam = _slam(cfg, K)
    slam.load_state_dict(copy.deepcopy(state))
    for rgb, depth, gt in seq[A:]:
        slam.step(rgb, depth, gt)
    return slam


def _flags(slam: SpSlam) -> dict[int, list[str]]:
    return {s.frame: s.flag_list() for s in slam.stats if s.flags}


def test_clean_sequence_is_ok(prefix):
    frames = prefix[0]
    slam = _go_on(prefix, frames)
    v = slam.verdict()
    assert _flags(slam) == {} and v.verdict == "ok", v.reason
    st = slam.stats
    assert all(s.depth_fraction == 1.0 for s in st)  # the generator's depth is complete
    assert all(s.map_hit > 0.9 for s in st[1:]) and np.isnan(st[0].map_hit)
    assert np.isnan(st[1].jump_m) and all(np.isfinite(s.jump_m) for s in st[2:])
    assert all(np.isfinite(s.loss_ratio) for s in st[6:])


def _swapped(prefix) -> list:
    """Frame A exchanged with frame N - 3, seven frames later along the path."""
    seq = list(prefix[0])
    seq[A], seq[N - 3] = seq[N - 3], seq[A]
    return seq


def test_swapped_frame_is_flagged(prefix):
    """Without recovery the swapped frame's tracked loss spikes."""
    slam = _go_on(prefix, _swapped(prefix), recover=False)
    flags, v = _flags(slam), slam.verdict()
    assert min(flags) == A and "loss_spike" in flags[A], flags
    assert v.verdict in ("suspect", "failed") and v.flagged_frames[0] == A, v.reason
    assert slam.recovered == []


def test_swapped_frame_is_recovered_and_still_flagged(prefix):
    """With recovery (the default) the loss spike sends frame A back to tracking from the
    odometry start; its result has the lower loss, and the frame is still flagged (its pose
    jumped from the velocity prediction), so the verdict still points at it."""
    paper = _go_on(prefix, _swapped(prefix), recover=False)
    slam = _go_on(prefix, _swapped(prefix))
    assert A in slam.recovered
    assert slam.stats[A].track_loss < paper.stats[A].track_loss
    flags, v = _flags(slam), slam.verdict()
    assert min(flags) == A and {"loss_spike", "pose_jump"} & set(flags[A]), flags
    assert v.verdict in ("suspect", "failed") and v.flagged_frames[0] == A, v.reason


def test_dropped_frames_are_flagged(prefix):
    """Six frames missing after frame A - 1: the camera jumps."""
    seq = prefix[0][:A] + prefix[0][A + 6:]
    slam = _go_on(prefix, seq)
    flags, v = _flags(slam), slam.verdict()
    assert min(flags) == A and {"loss_spike", "pose_jump"} & set(flags[A]), flags
    assert v.verdict in ("suspect", "failed") and v.flagged_frames[0] == A, v.reason


def test_blank_depth_flagged_in_frames_csv_summary_and_report(tmp_path, capsys):
    scene = tiny_scene(tmp_path, N, W, H)
    depths = sorted((scene / "depth").iterdir())
    blank = (10, 11, 12)
    for k in blank:
        assert cv2.imwrite(str(depths[k]), np.zeros((H, W), np.uint16))
    ws = tmp_path / "ws"
    code, _, err = run_cli(capsys, "ingest", scene, ws, "--recipe", "synthetic")
    assert code == 0, err
    sets = [a for s in LIGHT for a in ("--set", s)]
    code, out, err = run_cli(capsys, "slam", ws, *sets)
    assert code == 0, err
    with open(ws / "slam" / "frames.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["frame"]) for r in rows if r["flags"]] == list(blank)
    assert all(r["flags"] == "low_depth" and float(r["depth_fraction"]) == 0.0
               for r in rows if int(r["frame"]) in blank)
    health = json.loads((ws / "manifest.json").read_text())["stages"]["slam"]["result"]["health"]
    assert health["verdict"] == "suspect" and health["flagged_frames"] == list(blank)
    assert health["counts"] == {"low_depth": 3}
    assert "slam: verdict suspect: 3 of 20 frames flagged (low_depth 3); frames 10, 11, 12" in out
    code, _, err = run_cli(capsys, "eval", ws)
    assert code == 0, err
    metrics = json.loads((ws / "eval" / "metrics.json").read_text())
    assert metrics["health"] == health
    report = (ws / "eval" / "report.md").read_text()
    assert "**Scan verdict: suspect: 3 of 20 frames flagged (low_depth 3); frames 10, 11, 12**" \
        in report
    assert "Scan verdict: suspect" in (ws / "eval" / "report.html").read_text()
    # stricter verdict rules: the same frames.csv, a new verdict, and eval follows it
    code, out, err = run_cli(capsys, "slam", ws, *sets, "--set", "health.failed_fraction=0.1")
    assert code == 0 and "up to date" not in out, err
    assert "slam: verdict failed: 3 of 20 frames flagged (low_depth 3): at least 10% of the " \
        "scan" in out
    code, out, err = run_cli(capsys, "eval", ws, "--set", "health.failed_fraction=0.1")
    assert code == 0 and "up to date" not in out, err
    assert json.loads((ws / "eval" / "metrics.json").read_text())["health"]["verdict"] == "failed"
