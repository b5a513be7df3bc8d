"""The health measures, the frame flags and the scan verdict (spslam/health.py)."""

import math

import pytest
import torch

from spslam.config import HealthConfig
from spslam.geometry import matrix_to_pose7
from spslam.health import FrameHealth, depth_fraction, loss_ratio, map_hit, pose_jump, scan_verdict
from spslam.volume import CORNER_OFFSETS, SparseVolume, pack_coords

HC = HealthConfig()


def test_depth_fraction_counts_the_valid_range():
    d = torch.tensor([[0.0, 0.05, 0.1, 1.0], [10.0, 10.5, float("nan"), 2.0]])
    assert depth_fraction(d, 0.1, 10.0) == pytest.approx(4 / 8)
    assert depth_fraction(torch.zeros(3, 4), 0.1, 10.0) == 0.0
    assert depth_fraction(torch.zeros(0, 4), 0.1, 10.0) == 0.0


def test_loss_ratio_against_the_running_median():
    hist = [1.0, float("nan"), 2.0, 3.0, 100.0, 2.0]
    # window 4 over the finite ones: [2, 3, 100, 2] -> torch's lower median 2
    assert loss_ratio(6.0, hist, window=4, min_history=3) == pytest.approx(3.0)
    assert loss_ratio(6.0, hist, window=20, min_history=3) == pytest.approx(3.0)  # median 2
    assert math.isnan(loss_ratio(6.0, hist, window=20, min_history=6))  # 5 finite only
    assert math.isnan(loss_ratio(float("nan"), hist, window=4, min_history=1))
    assert math.isnan(loss_ratio(1.0, [0.0, 0.0, 0.0], window=4, min_history=1))


def _pose(angle_deg: float, t) -> torch.Tensor:
    a = math.radians(angle_deg)
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3] = torch.tensor([[math.cos(a), 0, math.sin(a)], [0, 1, 0],
                              [-math.sin(a), 0, math.cos(a)]])
    T[:3, 3] = torch.tensor(t, dtype=torch.float64)
    return matrix_to_pose7(T).float()


def test_pose_jump_known_values_and_identity():
    a = _pose(10.0, (1.0, 2.0, 3.0))
    assert pose_jump(a, a) == pytest.approx((0.0, 0.0), abs=1e-3)
    m, deg = pose_jump(a, _pose(12.5, (1.03, 2.0, 2.96)))
    assert m == pytest.approx(0.05, abs=1e-5) and deg == pytest.approx(2.5, abs=1e-3)


def test_map_hit_counts_points_in_allocated_voxels():
    vol = SparseVolume(0.04, 8)
    ijk = torch.tensor([0, 0, 25]) + CORNER_OFFSETS  # the voxel [0, .04] x [0, .04] x [1, 1.04]
    vol.fuse(pack_coords(ijk), torch.zeros(8, 8), torch.ones(8))
    K = torch.tensor([[100.0, 0, 0], [0, 100.0, 0], [0, 0, 1]])
    depth = torch.full((1, 8), 1.02)  # pixel u lands at x = 0.0102 u
    ident = _pose(0.0, (0.0, 0.0, 0.0))
    assert map_hit(vol, depth, K, ident, 0.1, 10.0, stride=1) == pytest.approx(4 / 8)
    assert map_hit(vol, depth, K, ident, 0.1, 10.0, stride=2) == pytest.approx(2 / 4)
    shifted = _pose(0.0, (0.02, 0.0, 0.0))  # x = 0.02 + 0.0102 u: u = 0, 1 inside
    assert map_hit(vol, depth, K, shifted, 0.1, 10.0, stride=1) == pytest.approx(2 / 8)
    depth[0, 5:] = 0.0  # invalid pixels are not counted
    assert map_hit(vol, depth, K, ident, 0.1, 10.0, stride=1) == pytest.approx(4 / 5)
    assert math.isnan(map_hit(vol, torch.zeros(1, 8), K, ident, 0.1, 10.0, stride=1))
    assert math.isnan(map_hit(SparseVolume(0.04, 8), depth, K, ident, 0.1, 10.0, stride=1))


def test_frame_flags_name_each_broken_threshold():
    assert FrameHealth().flags(HC) == []  # nothing measured: nothing flagged
    ok = FrameHealth(1.0, 1.0, 0.001, 0.1, 0.99)
    assert ok.flags(HC) == []
    assert FrameHealth(HC.min_depth_fraction - 0.01).flags(HC) == ["low_depth"]
    bad = FrameHealth(0.0, HC.loss_ratio * 1.1, HC.jump_m * 1.1, 0.0, HC.min_map_hit - 0.1)
    assert bad.flags(HC) == ["low_depth", "loss_spike", "pose_jump", "off_map"]
    assert FrameHealth(1.0, 1.0, 0.0, HC.jump_deg + 0.1, 1.0).flags(HC) == ["pose_jump"]
    assert FrameHealth(1.0, 1.0, 0.0, 0.0, 1.0, HC.min_geometry / 2).flags(HC) == [
        "weak_geometry"]
    assert FrameHealth(1.0, 1.0, 0.0, 0.0, 1.0, HC.min_geometry * 2).flags(HC) == []


def test_weak_geometry_makes_a_scan_suspect_never_failed():
    hc = HealthConfig(suspect_frames=1, failed_fraction=0.5, failed_run=4)
    flags = [["weak_geometry"] if 5 <= k < 17 else [] for k in range(20)]  # 12 in a row, 60 %
    v = scan_verdict(flags, hc)
    assert v.verdict == "suspect" and v.counts == {"weak_geometry": 12}
    assert v.flagged_frames == list(range(5, 17))
    # a weak frame is no failure frame: between two runs of 3 it is a gap, which joins them
    # into a run of 6 (failed_gap 1) or not (0)
    flags = [[] for _ in range(20)]
    for k in (2, 3, 4, 6, 7, 8):
        flags[k] = ["pose_jump"]
    flags[5] = ["weak_geometry"]
    v = scan_verdict(flags, hc)
    assert v.verdict == "failed" and "6 of frames 2-8" in v.reason, v.reason
    strict = HealthConfig(suspect_frames=1, failed_fraction=0.5, failed_run=4, failed_gap=0)
    assert scan_verdict(flags, strict).verdict == "suspect"
    flags[5] = ["weak_geometry", "pose_jump"]  # a failure flag on the weak frame: a run of 7
    v = scan_verdict(flags, strict)
    assert v.verdict == "failed" and "7 in a row from frame 2" in v.reason


def test_scan_verdict_rules():
    hc = HealthConfig(suspect_frames=2, failed_fraction=0.5, failed_run=4)
    n = 20
    flags = [[] for _ in range(n)]
    v = scan_verdict(flags, hc)
    assert (v.verdict, v.flagged_frames, v.reason) == ("ok", [], "no frame of 20 flagged")
    flags[7] = ["loss_spike", "pose_jump"]
    v = scan_verdict(flags, hc)
    assert v.verdict == "ok" and v.flagged_frames == [7]  # under suspect_frames
    flags[12] = ["pose_jump"]
    v = scan_verdict(flags, hc)
    assert v.verdict == "suspect" and v.flagged_frames == [7, 12]
    assert v.counts == {"loss_spike": 1, "pose_jump": 2}
    assert v.reason == "2 of 20 frames flagged (loss_spike 1, pose_jump 2)"
    for k in (13, 14, 15):  # 12-15: four in a row
        flags[k] = ["off_map"]
    v = scan_verdict(flags, hc)
    assert v.verdict == "failed" and "4 in a row from frame 12" in v.reason
    flags = [["low_depth"] if k % 2 else [] for k in range(n)]  # half, never two in a row
    v = scan_verdict(flags, hc)
    assert v.verdict == "failed" and "10 of frames 1-19" in v.reason  # a run over gaps of 1
    v = scan_verdict(flags, HealthConfig(suspect_frames=2, failed_fraction=0.5, failed_run=4,
                                         failed_gap=0))
    assert v.verdict == "failed" and "at least 50% of the scan" in v.reason
    assert v.as_dict() == {"verdict": "failed", "reason": v.reason,
                           "flagged_frames": list(range(1, n, 2)), "counts": {"low_depth": 10}}


def test_a_run_of_loss_spikes_alone_is_suspect_not_failed():
    """The loss climbs for a dozen frames by itself where the camera turns to content no frame
    encoded: a run of loss_spike alone is suspect (named in the reason); the same run with one
    frame that also jumped, lost the map or its depth fails; loss_alone_fails restores the
    plain run rule."""
    hc = HealthConfig(suspect_frames=1, failed_fraction=0.5, failed_run=4)
    flags = [["loss_spike"] if 5 <= k < 12 else [] for k in range(20)]  # 7 in a row, 35 %
    v = scan_verdict(flags, hc)
    assert v.verdict == "suspect", v.reason
    assert v.reason.endswith("7 in a row from frame 5 with loss_spike alone (no low_depth, "
                             "pose_jump or off_map among them: not a failure)")
    assert scan_verdict(flags, HealthConfig(suspect_frames=1, failed_fraction=0.5, failed_run=4,
                                            loss_alone_fails=True)).verdict == "failed"
    for extra in ("pose_jump", "off_map", "low_depth"):
        backed = [list(f) for f in flags]
        backed[9].append(extra)
        v = scan_verdict(backed, hc)
        assert v.verdict == "failed" and "7 in a row from frame 5" in v.reason, (extra, v.reason)
    # a pose jump next to the run (not in it) does not lend it support
    flags[14] = ["pose_jump"]
    assert scan_verdict(flags, hc).verdict == "suspect"
    flags[13] = ["weak_geometry"]  # nor across a warning-only frame
    assert scan_verdict(flags, hc).verdict == "suspect"
    # the fraction rule counts every failure flag, loss_spike alone included
    many = [["loss_spike"] if k % 2 else [] for k in range(20)]
    assert scan_verdict(many, hc).verdict == "failed"


def test_a_failed_run_goes_over_single_unflagged_frames():
    hc = HealthConfig(suspect_frames=1, failed_fraction=0.9, failed_run=4)
    flags = [[] for _ in range(30)]
    for k in (3, 5, 7):  # three flagged frames over single gaps: no run of 4
        flags[k] = ["off_map"]
    assert scan_verdict(flags, hc).verdict == "suspect"
    flags[8] = ["off_map"]  # 3, 5, 7, 8: four
    v = scan_verdict(flags, hc)
    assert v.verdict == "failed" and "4 of frames 3-8" in v.reason, v.reason
    flags[5], flags[6] = [], ["off_map"]  # 3 _ _ 6 7 8: two unflagged frames end a run
    assert scan_verdict(flags, hc).verdict == "suspect"
    assert scan_verdict(flags, HealthConfig(suspect_frames=1, failed_fraction=0.9, failed_run=4,
                                            failed_gap=2)).verdict == "failed"
