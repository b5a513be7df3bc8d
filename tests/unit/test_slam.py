"""The SLAM loop on a tiny generated sequence: strategies, ablations and state round trips."""

import math
import warnings

import numpy as np
import pytest
import torch

from pipeline.recipes import load_recipe
from spslam.slam import IDENTITY7, SpSlam

FAST = ["mapping.iters_first=3", "mapping.iters=2", "tracking.iters=2", "tracking.pixels=64",
        "mapping.pixels=128", "pixeldb.per_frame=300"]


@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    import cv2

    from pipeline.io.trajectory import read_tum
    from pipeline.synth.synth import SynthOptions, generate

    root = tmp_path_factory.mktemp("slam") / "scene"
    generate(root, SynthOptions(frames=6, width=48, height=36))
    _, poses = read_tum(root / "groundtruth.txt")
    out = []
    for i, (rgb_p, d_p) in enumerate(zip(sorted((root / "rgb").iterdir()),
                                         sorted((root / "depth").iterdir()), strict=True)):
        rgb = cv2.imread(str(rgb_p))[..., ::-1].copy()
        depth = cv2.imread(str(d_p), cv2.IMREAD_UNCHANGED).astype(np.float32) / 5000
        out.append((torch.from_numpy(rgb), torch.from_numpy(depth), torch.from_numpy(poses[i])))
    import json

    intr = json.loads((root / "intrinsics.json").read_text())
    K = torch.tensor([[intr["fx"], 0, intr["cx"]], [0, intr["fy"], intr["cy"]], [0, 0, 1.0]])
    return out, K


def _run(frames, K, extra=(), n=None):
    cfg = load_recipe("synthetic", FAST + list(extra))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        slam = SpSlam(cfg, K, 48, 36)
    for rgb, depth, gt in frames[:n]:
        slam.step(rgb, depth, gt)
    return slam


def test_loop_records_every_frame_and_maps_on_schedule(frames):
    seq, K = frames
    slam = _run(seq, K, ["tracking.iters_no_velocity=5"])
    assert slam.num_frames == 6
    assert torch.allclose(slam.poses_matrix()[0], torch.eye(4))
    mapped = [s.frame for s in slam.stats if s.map_iters > 0]
    assert mapped == [0, 5]
    assert slam.stats[0].map_iters == 3 and slam.stats[5].map_iters == 2
    # frame 1 has no velocity to start from: it gets tracking.iters_no_velocity iterations
    tc = slam.cfg.tracking
    assert slam.stats[1].track_iters == max(tc.iters, tc.iters_no_velocity)
    assert all(s.track_iters == 2 for s in slam.stats[2:])
    assert slam.field.volume.num_voxels > 0


def test_tracking_disabled_uses_ground_truth(frames):
    seq, K = frames
    slam = _run(seq, K, ["tracking.enabled=false"])
    gt = torch.stack([g for _, _, g in seq]).float()
    assert torch.allclose(slam.poses_matrix(), gt, atol=1e-5)


def test_keyframe_strategy(frames):
    seq, K = frames
    slam = _run(seq, K, ["mapping.strategy=keyframe", "mapping.keyframe_every=4"])
    assert slam.keyframes == [0, 4]
    assert [s.frame for s in slam.stats if s.map_iters > 0] == [0, 5]


def _fused_after_first_map(seq, K, fusion: bool):
    """(slam, corner keys, embeddings) after frame 0 (mapped), then frames 1-4 integrated with
    ground-truth poses and no mapping step among them."""
    slam = _run(seq, K, ["tracking.enabled=false", f"volume.fusion={str(fusion).lower()}",
                         "volume.band_init=projective"], n=1)
    vol = slam.field.volume
    keys, emb = vol.keys.clone(), vol.embeddings.detach().clone()
    settled = vol.settled.clone()
    for rgb, depth, gt in seq[1:5]:
        slam.step(rgb, depth, gt)
    assert all(s.map_iters == 0 for s in slam.stats[1:5])
    return slam, keys, emb, settled


def test_fusion_off_only_inserts(frames):
    """Fusion off: a frame allocates and encodes its new corners only; every corner already
    settled keeps the embedding mapping left it (band corners frame 0 did not see take a code from
    the frame that first sees them: volume.band_init). Fusion on moves them (the prior's
    average)."""
    seq, K = frames
    off, keys, emb, settled = _fused_after_first_map(seq, K, fusion=False)
    vol, n = off.field.volume, len(keys)
    assert vol.num_corners > n                      # frames 1-4 did insert corners
    assert torch.equal(vol.keys[:n], keys)          # the old ones kept their rows
    assert torch.equal(vol.embeddings.detach()[:n][settled], emb[settled])
    late = vol.settled[:n] & ~settled               # settled by frames 1-4 (a later view)
    assert late.any() and not torch.equal(vol.embeddings.detach()[:n][late], emb[late])
    same = ~vol.settled[:n]                         # still unseen: untouched
    assert torch.equal(vol.embeddings.detach()[:n][same], emb[same])
    on, keys_on, emb_on, _ = _fused_after_first_map(seq, K, fusion=True)
    # ground-truth poses: the same corners are allocated, only their fusion differs
    assert on.field.volume.num_corners == vol.num_corners and torch.equal(keys_on, keys)
    assert not torch.equal(on.field.volume.embeddings.detach()[:n], emb_on)
    assert not torch.equal(on.field.volume.weights, vol.weights)


PAPER = ["tracking.odometry=none", "tracking.recover_ratio=0", "tracking.weak_geometry=0"]
ODOMETRY = ["tracking.odometry=always", "tracking.recover_ratio=1.0", "tracking.recover_rise=0"]


@pytest.mark.parametrize("extra", [PAPER, ODOMETRY], ids=["paper", "odometry"])
def test_state_dict_round_trip_continues_identically(frames, extra):
    import io

    seq, K = frames
    ref = _run(seq, K, extra)
    part = _run(seq, K, extra, n=3)
    buf = io.BytesIO()
    torch.save(part.state_dict(), buf)  # as a checkpoint stores it
    buf.seek(0)
    state = torch.load(buf, weights_only=True)
    assert (state["reference"] is not None) == (extra is ODOMETRY)
    cfg = load_recipe("synthetic", FAST + list(extra))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        resumed = SpSlam(cfg, K, 48, 36)
    resumed.load_state_dict(state)
    for rgb, depth, gt in seq[3:]:
        resumed.step(rgb, depth, gt)
    assert torch.equal(resumed.poses, ref.poses)
    for k, v in ref.field.state_dict().items():
        assert torch.equal(resumed.field.state_dict()[k], v), k


def _tracked_and_final(seq, K, extra):
    cfg = load_recipe("synthetic", FAST + list(extra))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        slam = SpSlam(cfg, K, 48, 36)
    tracked = []
    for rgb, depth, gt in seq:
        slam.step(rgb, depth, gt)
        tracked.append(slam.poses[-1].clone())
    return torch.stack(tracked), slam.poses


@pytest.mark.parametrize("optimise", [True, False])
def test_mapping_pose_optimisation_switch(frames, optimise):
    seq, K = frames
    tracked, final = _tracked_and_final(seq, K, [f"mapping.optimise_poses={optimise}"])
    # frame 5 is a mapping step: with the switch on, it moves the poses of frames 1..4
    assert torch.equal(final[0], tracked[0])
    assert torch.equal(final[1:5], tracked[1:5]) is not optimise


def test_tracking_computes_no_map_gradients(frames):
    """Tracking optimises the pose only: the field's parameters get no gradient and keep
    requires_grad afterwards (mapping needs it)."""
    from spslam.tracking import track_frame

    seq, K = frames
    slam = _run(seq, K, n=3)
    params = list(slam.field.parameters())
    for p in params:
        p.grad = None  # mapping leaves its last gradients
    assert params and all(p.requires_grad for p in params)
    rgb, depth, _ = seq[3]
    res = track_frame(slam.field, rgb.float() / 255, depth, slam.K, slam.poses[-1], slam.cfg,
                      torch.Generator().manual_seed(0), iters=3)
    assert len(res.losses) == 3 and torch.isfinite(res.pose).all()
    assert all(p.requires_grad and p.grad is None for p in params)


def test_held_out_frames_never_enter_the_map(frames):
    """mapping.heldout_every=3: frames 2 and 5 are tracked but store no pixels, are not fused,
    and are never selected for mapping."""
    import spslam.slam as slam_mod

    seq, K = frames
    selected = []
    real = slam_mod.map_step

    def spy(field, poses, ids, *args, **kwargs):
        selected.append(ids.tolist())
        return real(field, poses, ids, *args, **kwargs)

    slam_mod.map_step = spy
    try:
        slam = _run(seq, K, ["mapping.heldout_every=3"])
    finally:
        slam_mod.map_step = real
    assert slam.num_frames == 6 and torch.isfinite(slam.poses).all()
    assert [slam.held_out(k) for k in range(6)] == [False, False, True, False, False, True]
    for k in range(6):
        n = slam.pixeldb.frame_pixels(k)[2].numel()
        assert (n == 0) == slam.held_out(k), (k, n)
    assert selected and all(2 not in ids and 5 not in ids for ids in selected)


def test_ground_truth_entry_of_the_mapping_floor_benchmark(frames):
    """bench/bench_ba_floor.py's loop enters every frame at its ground-truth pose relative to
    frame 0 (mapping without iterations leaves them there), and mapping then moves them."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))
    from bench_ba_floor import GroundTruthEntry

    seq, K = frames
    rel = [np.linalg.inv(seq[0][2].numpy()) @ gt.numpy() for _, _, gt in seq]
    for iters, moved in ((0, False), (2, True)):
        cfg = load_recipe("synthetic", FAST + [f"mapping.iters_first={iters}",
                                               f"mapping.iters={iters}"])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            loop = GroundTruthEntry(cfg, K, 48, 36)
        for rgb, depth, gt in seq:
            loop.step(rgb, depth, gt)
        err = np.abs(loop.poses_matrix().numpy() - np.stack(rel)).max()
        assert (err > 1e-4) == moved, err
        assert err < 0.05


def test_odometry_coverage_starts_unseen_frames_from_odometry(frames):
    """tracking.odometry_coverage: a frame whose view lies less than that fraction on the
    observed map starts from odometry. At 1.0 (never that much seen) every frame does; at 0
    only frame 1 (tracking.odometry=first); with a trust region the tracked poses stay within it
    of odometry's."""
    seq, K = frames
    base = ["tracking.odometry=first", "tracking.recover_ratio=0", "tracking.weak_geometry=0"]
    off = _run(seq, K, base)
    assert off.timers.calls["odometry"] == 1
    on = _run(seq, K, base + ["tracking.odometry_coverage=1.0"])
    assert on.timers.calls["odometry"] == len(seq) - 1
    trust = _run(seq, K, base + ["tracking.odometry_coverage=1.0",
                                 "tracking.odometry_trust_m=0.0005",
                                 "tracking.odometry_trust_deg=0.01"])
    assert not torch.equal(trust.poses, on.poses)


def test_map_seen_counts_observed_voxels_only(frames):
    from spslam.health import map_hit, map_seen

    seq, K = frames
    slam = _run(seq, K, ["tracking.enabled=false", "volume.band_init=projective"], n=1)
    rgb, depth, gt = seq[0]
    pose = slam.poses[0]
    v = slam.cfg.volume
    hit = map_hit(slam.field.volume, depth, K, pose, v.min_depth, v.max_depth, 1)
    seen = map_seen(slam.field.volume, depth, K, pose, v.min_depth, v.max_depth, 1)
    assert 0.7 < seen <= hit <= 1.0  # the encoder skips some pixels (stride, no normal)
    moved = pose.clone()
    moved[:3] += torch.tensor([0.0, 0.0, -0.5])  # the surface 0.5 m further: outside the map
    far = map_seen(slam.field.volume, depth, K, moved, v.min_depth, v.max_depth, 1)
    assert far < 0.2
    empty = _run(seq, K, ["tracking.enabled=false"], n=0)
    assert math.isnan(map_seen(empty.field.volume, depth, K, pose, v.min_depth, v.max_depth, 1))


@pytest.mark.parametrize("rise, climb_recovers", [(0.0, True), (2.0, False)])
def test_recovery_on_a_sudden_rise_only_with_recover_rise(frames, rise, climb_recovers):
    """tracking.recover_rise: a loss 3x over the running median after a steady climb of 1.3x
    a frame (new content coming into view) is re-tracked only without it; a jump after a
    steady run is re-tracked either way."""
    from types import SimpleNamespace

    from spslam.slam import FrameStats

    seq, K = frames
    slam = _run(seq, K, [f"tracking.recover_rise={rise}"], n=0)
    calls = []

    def start(rgb, depth, init):
        calls.append(1)
        return init  # "no odometry": _recover keeps the first result

    slam._odometry_start = start
    rgb, depth, _ = seq[0]
    init = torch.tensor(IDENTITY7)

    def recovered(history, loss):
        calls.clear()
        slam.stats = [FrameStats(k, x, 10, 0.0, 0, 0.0, 0.0, 0) for k, x in enumerate(history)]
        slam._recover(len(history), rgb, depth, init, SimpleNamespace(loss=loss), 10, 40)
        return bool(calls)

    climb = [0.01 * 1.3 ** k for k in range(20)]
    assert recovered(climb, climb[-1] * 1.3) is climb_recovers
    assert recovered([0.3, 0.4, 0.35, 0.5] * 5, 2.0)
    assert not recovered([0.3, 0.4, 0.35, 0.5] * 5, 0.5)
