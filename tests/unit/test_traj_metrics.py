"""Trajectory metrics: association, alignment, ATE and RPE (spslam.traj_metrics)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from spslam.traj_metrics import align, associate, ate, rpe

DATA = Path(__file__).resolve().parents[1] / "data" / "tum-trajectories"


def read_tum(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(N,) stamps and (N, 4, 4) camera-to-world poses from a TUM file (t tx ty tz qx qy qz qw)."""
    a = np.loadtxt(path, comments="#")
    T = np.tile(np.eye(4), (len(a), 1, 1))
    T[:, :3, :3] = Rotation.from_quat(a[:, 4:8]).as_matrix()
    T[:, :3, 3] = a[:, 1:4]
    return a[:, 0], T


def trajectory(n: int = 120, seed: int = 0, rate: float = 30.0):
    """A smooth random trajectory: (n,) stamps and (n, 4, 4) camera-to-world poses."""
    rng = np.random.default_rng(seed)
    t = 100.0 + np.arange(n) / rate
    s = np.linspace(0, 2 * np.pi, n)
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, 3] = np.stack([np.cos(s), np.sin(2 * s), 0.3 * s], 1) + 0.01 * rng.normal(size=(n, 3))
    rv = np.stack([0.2 * np.sin(s), 0.5 * s, 0.1 * np.cos(3 * s)], 1)
    T[:, :3, :3] = Rotation.from_rotvec(rv).as_matrix()
    return t, T


def rigid(rotvec=(0.3, -0.5, 1.1), trans=(1.0, -2.0, 0.5)) -> np.ndarray:
    W = np.eye(4)
    W[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    W[:3, 3] = trans
    return W


# --- the reference value ----------------------------------------------------------------------


def test_fr2_desk_orb_ate_matches_reference_tools():
    t_est, p_est = read_tum(DATA / "fr2_desk_ORB.txt")
    t_gt, p_gt = read_tum(DATA / "fr2_desk_groundtruth.txt")
    r = ate(t_est, p_est, t_gt, p_gt, max_diff=0.02, align="se3")
    assert abs(r.rmse - 0.0081) <= 0.0001
    # the same greedy association as TUM evaluate_ate.py, which reports 0.008144 m
    assert r.rmse == pytest.approx(0.008144, abs=5e-7)
    assert r.matched == 2223
    assert r.scale == 1.0
    assert np.linalg.det(r.rotation) == pytest.approx(1.0)
    assert r.errors.shape == (r.matched,) and r.aligned_xyz.shape == (r.matched, 3)
    assert r.mean <= r.rmse <= r.max and r.median <= r.max


# --- association ------------------------------------------------------------------------------


def test_associate_exact_and_shifted_stamps():
    t = np.arange(10) * 0.1
    ie, ig = associate(t, t)
    np.testing.assert_array_equal(ie, np.arange(10))
    np.testing.assert_array_equal(ig, np.arange(10))
    assert len(associate(t + 0.01, t, max_diff=0.02)[0]) == 10
    assert len(associate(t + 0.03, t, max_diff=0.02)[0]) == 0
    ie, ig = associate(t + 0.03, t, max_diff=0.02, offset=-0.03)
    np.testing.assert_array_equal(ie, ig)
    assert len(ie) == 10


def test_associate_is_one_to_one_and_greedy_by_difference():
    # two estimates near one ground-truth stamp: only the closer one is kept
    ie, ig = associate([0.995, 1.004], [1.0])
    assert ie.tolist() == [1] and ig.tolist() == [0]
    # greedy: the pair with the smallest difference (0.01 <-> 0.015) wins over 0.01 <-> 0.0
    ie, ig = associate([0.01], [0.0, 0.015])
    assert ig.tolist() == [1]
    # the bound is inclusive (0.25 and 0.5 are exact in binary), and 0 matches equal stamps only
    assert len(associate([0.25], [0.5], max_diff=0.25)[0]) == 1
    assert len(associate([0.25], [0.5], max_diff=0.2499)[0]) == 0
    assert associate([1.0, 2.0], [2.0, 3.0], max_diff=0.0)[0].tolist() == [1]


def test_associate_pairs_colour_and_depth_frames_one_to_one():
    """The readers' use: depth stamps against colour stamps, pairs in colour time order."""
    def pairs(first, second, max_diff):
        return list(zip(*(a.tolist() for a in associate(first, second, max_diff)), strict=True))

    # 0.012 is nearer to 0.01 than 0.0 is: only (1, 0) survives; 0.5 has no partner
    assert pairs([0.0, 0.012, 0.5], [0.01], 0.02) == [(1, 0)]
    assert pairs([0.0, 1.0], [1.01, 0.005], 0.02) == [(0, 1), (1, 0)]
    assert pairs([0.0], [0.5], 0.02) == []
    assert pairs([], [], 0.02) == []


def test_associate_unsorted_inputs_are_sorted_by_gt_time():
    ie, ig = associate([0.3, 0.1, 0.2], [0.2, 0.3, 0.1])
    assert ig.tolist() == [2, 0, 1] and ie.tolist() == [1, 2, 0]


# --- alignment --------------------------------------------------------------------------------


def test_align_recovers_a_known_similarity():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(50, 3))
    W = rigid()
    y = 2.5 * x @ W[:3, :3].T + W[:3, 3]
    R, t, s = align(x, y, mode="sim3")
    np.testing.assert_allclose(R, W[:3, :3], atol=1e-10)
    np.testing.assert_allclose(t, W[:3, 3], atol=1e-10)
    assert s == pytest.approx(2.5)
    R, t, s = align(x, y, mode="se3")
    assert s == 1.0
    R, t, s = align(x, y, mode="none")
    np.testing.assert_array_equal(R, np.eye(3))
    assert s == 1.0 and not t.any()


def test_align_never_returns_a_reflection():
    rng = np.random.default_rng(2)
    x = rng.normal(size=(40, 3))
    y = x * np.array([1.0, 1.0, -1.0])  # a mirror image: the best orthogonal map is a reflection
    R, _, _ = align(x, y, mode="se3")
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)


def test_align_errors():
    x = np.zeros((5, 3))
    with pytest.raises(ValueError, match="mode"):
        align(x, x, mode="affine")
    with pytest.raises(ValueError, match="shape"):
        align(np.zeros((5, 2)), x)
    with pytest.raises(ValueError, match="points"):
        align(x, np.zeros((4, 3)))
    with pytest.raises(ValueError, match="at least 3"):
        align(x[:2], x[:2])
    with pytest.raises(ValueError, match="sim3"):
        align(x, x + 1.0, mode="sim3")


# --- ATE --------------------------------------------------------------------------------------


def test_ate_of_a_trajectory_against_itself_is_zero():
    t, T = trajectory()
    for mode in ("se3", "sim3", "none"):
        r = ate(t, T, t, T, align=mode)
        assert r.rmse < 1e-12 and r.max < 1e-12 and r.matched == len(t)


def test_ate_identity_poses_singular_case():
    t = np.arange(5) * 0.1
    T = np.tile(np.eye(4), (5, 1, 1))
    assert ate(t, T, t, T, align="none").rmse == 0.0
    assert ate(t, T, t, T, align="se3").rmse < 1e-12


def test_ate_rigid_motion_needs_se3_and_scale_needs_sim3():
    t, T = trajectory()
    moved = rigid() @ T
    assert ate(t, moved, t, T, align="se3").rmse < 1e-10
    assert ate(t, moved, t, T, align="none").rmse > 0.5
    scaled = moved.copy()
    scaled[:, :3, 3] *= 0.4
    assert ate(t, scaled, t, T, align="se3").rmse > 0.05
    r = ate(t, scaled, t, T, align="sim3")
    assert r.rmse < 1e-10 and r.scale == pytest.approx(1 / 0.4)


def test_ate_known_constant_error():
    t, T = trajectory()
    est = T.copy()
    est[:, :3, 3] += [0.0, 0.0, 0.05]
    r = ate(t, est, t, T, align="none")
    assert r.rmse == pytest.approx(0.05) and r.std == pytest.approx(0.0, abs=1e-12)


def test_ate_time_offset_and_partial_association():
    t, T = trajectory()
    r = ate(t[::2] + 0.5, T[::2], t, T, offset=-0.5)
    assert r.matched == len(t[::2]) and r.rmse < 1e-10
    np.testing.assert_array_equal(r.idx_gt, np.arange(0, len(t), 2))


def test_ate_result_is_plain_data():
    t, T = trajectory()
    r = ate(t, rigid() @ T, t, T)
    d = json.loads(json.dumps(r.to_dict()))
    assert d["protocol"] == {"metric": "ate_translation", "unit": "m",
                             "association": "greedy_min_diff", "max_diff_s": 0.02,
                             "offset_s": 0.0, "align": "se3"}
    assert len(d["errors"]) == len(t) and len(d["rotation"]) == 3
    assert "errors" not in r.to_dict(arrays=False)


def test_ate_errors():
    t, T = trajectory(10)
    with pytest.raises(ValueError, match="shape"):
        ate(t, T[:, :3], t, T)
    with pytest.raises(ValueError, match="stamps"):
        ate(t[:-1], T, t, T)
    with pytest.raises(ValueError, match="no timestamps"):
        ate(t + 10.0, T, t, T)
    bad = T.copy()
    bad[0, 0, 3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        ate(t, bad, t, T)
    with pytest.raises(ValueError, match="mode"):
        ate(t, T, t, T, align="sim2")


# --- RPE --------------------------------------------------------------------------------------


def test_rpe_of_a_constant_world_offset_is_zero():
    t, T = trajectory()
    r = rpe(t, rigid() @ T, t, T)
    assert r.trans_max < 1e-10 and r.rot_max < 1e-6 and r.pairs == len(t) - 1


def test_rpe_known_translation_drift():
    t, T = trajectory()
    est = T.copy()
    est[:, :3, 3] += np.arange(len(t))[:, None] * np.array([0.0, 0.003, 0.004])
    r = rpe(t, est, t, T, delta=1)
    np.testing.assert_allclose(r.trans_errors, 0.005, atol=1e-12)
    assert r.rot_max < 1e-6
    assert rpe(t, est, t, T, delta=4).trans_rmse == pytest.approx(0.02)


def test_rpe_known_rotation_drift():
    n = 20
    t = np.arange(n) * 0.1
    gt = np.tile(np.eye(4), (n, 1, 1))
    est = gt.copy()
    est[:, :3, :3] = Rotation.from_euler("z", np.radians(2.0) * np.arange(n)[:, None]).as_matrix()
    r = rpe(t, est, t, gt)
    np.testing.assert_allclose(r.rot_errors, 2.0, atol=1e-9)
    assert r.trans_max < 1e-12


def test_rpe_delta_in_seconds_equals_frames_at_a_fixed_rate():
    t, T = trajectory(rate=30.0)
    est = T.copy()
    est[:, :3, 3] += 0.01 * np.random.default_rng(3).normal(size=(len(t), 3))
    a = rpe(t, est, t, T, delta=1.0, unit="seconds")
    b = rpe(t, est, t, T, delta=30, unit="frames")
    assert a.pairs == b.pairs == len(t) - 30
    np.testing.assert_allclose(a.trans_errors, b.trans_errors)
    json.dumps(a.to_dict())


def test_rpe_errors():
    t, T = trajectory(10)
    with pytest.raises(ValueError, match="unit"):
        rpe(t, T, t, T, unit="metres")
    with pytest.raises(ValueError, match="positive integer"):
        rpe(t, T, t, T, delta=0)
    with pytest.raises(ValueError, match="pairs"):
        rpe(t, T, t, T, delta=10)
    with pytest.raises(ValueError, match="shape"):
        rpe(t, T[0], t, T)


# --- purity -----------------------------------------------------------------------------------


def test_metrics_never_mutate_inputs():
    t, T = trajectory()
    est = rigid() @ T
    est[:, :3, 3] *= 0.7
    args = [t.copy(), est.copy(), t.copy(), T.copy()]
    before = [a.copy() for a in args]
    ate(*args, align="sim3")
    ate(*args, align="se3")
    rpe(*args, delta=2)
    rpe(*args, delta=0.5, unit="seconds")
    associate(args[0], args[2], offset=0.01)
    align(est[:, :3, 3], T[:, :3, 3], mode="sim3")
    for a, b in zip(args, before, strict=True):
        np.testing.assert_array_equal(a, b)
    for a in args:  # read-only inputs are fine too: nothing is written in place
        a.setflags(write=False)
    ate(*args, align="sim3")
    rpe(*args)
