"""The RGB-D odometry start of tracking (spslam.odometry) and its use in the SLAM loop."""

import json
import warnings

import cv2
import numpy as np
import pytest
import torch

from pipeline.io.trajectory import read_tum
from pipeline.recipes import load_recipe
from pipeline.synth.synth import SynthOptions, generate
from spslam.geometry import pose7_to_matrix
from spslam.odometry import rgbd_odometry
from spslam.slam import SpSlam

pytest.importorskip("open3d")


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("odometry") / "scene"
    generate(root, SynthOptions(frames=3, width=320, height=240))
    _, poses = read_tum(root / "groundtruth.txt")
    rgb = [torch.from_numpy(cv2.imread(str(p))[..., ::-1].copy())
           for p in sorted((root / "rgb").iterdir())]
    depth = [torch.from_numpy(cv2.imread(str(p), cv2.IMREAD_UNCHANGED).astype(np.float32) / 5000)
             for p in sorted((root / "depth").iterdir())]
    intr = json.loads((root / "intrinsics.json").read_text())
    K = torch.tensor([[intr["fx"], 0, intr["cx"]], [0, intr["fy"], intr["cy"]], [0, 0, 1.0]])
    return rgb, depth, poses, K


def _error(T: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    E = np.linalg.inv(truth) @ T
    deg = np.degrees(np.arccos(np.clip((np.trace(E[:3, :3]) - 1) / 2, -1, 1)))
    return float(np.linalg.norm(E[:3, 3])), float(deg)


def test_odometry_recovers_the_relative_motion(scene):
    rgb, depth, poses, K = scene
    truth = np.linalg.inv(poses[0]) @ poses[2]  # two frames apart: about 1.7 cm
    T = rgbd_odometry(rgb[0], depth[0], rgb[2], depth[2], K)
    assert T is not None
    metres, deg = _error(T, truth)
    moved = float(np.linalg.norm(truth[:3, 3]))
    assert moved > 0.01
    # the inverse motion (the wrong way round) would be 2x `moved` off
    assert metres < 0.2 * moved and deg < 0.3, (metres, deg, moved)
    metres_inv, _ = _error(np.linalg.inv(T), truth)
    assert metres_inv > moved


def test_odometry_on_strided_pixels_recovers_the_motion(scene):
    """scale=2 reads every second pixel with the intrinsics halved: the same motion, to the
    same tolerance as full resolution, from other pixels (not the full-resolution result)."""
    rgb, depth, poses, K = scene
    truth = np.linalg.inv(poses[0]) @ poses[2]
    full = rgbd_odometry(rgb[0], depth[0], rgb[2], depth[2], K)
    half = rgbd_odometry(rgb[0], depth[0], rgb[2], depth[2], K, scale=2)
    assert full is not None and half is not None
    moved = float(np.linalg.norm(truth[:3, 3]))
    metres, deg = _error(half, truth)
    assert metres < 0.2 * moved and deg < 0.3, (metres, deg, moved)
    assert not np.array_equal(half, full)


def test_odometry_repeats_bit_for_bit(scene):
    rgb, depth, _, K = scene
    runs = [rgbd_odometry(rgb[0], depth[0], rgb[1], depth[1], K) for _ in range(4)]
    assert all(np.array_equal(r, runs[0]) for r in runs)


def test_odometry_fails_cleanly_without_depth(scene):
    rgb, depth, _, K = scene
    assert rgbd_odometry(rgb[0], depth[0], rgb[1], torch.zeros_like(depth[1]), K) is None


def test_first_frame_starts_from_odometry(scene):
    """With tracking.odometry=first frame 1's start is odometry's estimate: with no tracking
    iterations at all the pose is that estimate, close to the truth, while the paper's start
    (frame 0's pose) is a whole frame's motion away."""
    rgb, depth, poses, K = scene
    got = {}
    for mode in ("none", "first"):
        cfg = load_recipe("synthetic", ["tracking.iters=0", "tracking.iters_no_velocity=0",
                                        "mapping.iters_first=2", "mapping.pixels=128",
                                        "pixeldb.per_frame=300", f"tracking.odometry={mode}"])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            slam = SpSlam(cfg, K, 320, 240)
        for k in range(2):
            slam.step(rgb[k], depth[k])
        P = pose7_to_matrix(slam.poses.detach().double()).numpy()
        got[mode] = _error(np.linalg.inv(P[0]) @ P[1], np.linalg.inv(poses[0]) @ poses[1])[0]
    moved = float(np.linalg.norm(poses[1][:3, 3] - poses[0][:3, 3]))
    assert got["none"] == pytest.approx(moved, rel=1e-3)
    assert got["first"] < 0.3 * moved, got
