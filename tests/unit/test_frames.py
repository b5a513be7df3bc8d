"""World frames: alignment of the estimated world to the ground truth, the +Y-up mesh frame, and
the trajectory MCAP's /tf tree read back with mcap and the Foxglove schemas."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipeline.io.frames import (
    Y_UP,
    align_worlds,
    cameras_up,
    gltf_transform,
    rotation_between,
    write_trajectory_mcap,
)
from pipeline.io.mcap_io import POSES_METADATA_NAME, ScanWriter
from tests.helpers_mcap import messages, named_frames, parents, reachable, tf_edges, transforms


def _rigid(rng) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    T[:3, 3] = rng.normal(size=3)
    return T


def _poses(rng, n: int) -> np.ndarray:
    return np.stack([_rigid(rng) for _ in range(n)])


def test_align_worlds_recovers_a_known_transform():
    rng = np.random.default_rng(1)
    gt, A = _poses(rng, 7), _rigid(rng)
    est = np.linalg.inv(A) @ gt
    np.testing.assert_allclose(align_worlds(est, gt), A, atol=1e-9)
    np.testing.assert_allclose(align_worlds(est[:1], gt[:1]), A, atol=1e-9)  # one frame is enough


def test_align_worlds_rejects_mismatched_shapes():
    with pytest.raises(ValueError):
        align_worlds(np.zeros((2, 4, 4)), np.zeros((3, 4, 4)))
    with pytest.raises(ValueError):
        align_worlds(np.zeros((0, 4, 4)), np.zeros((0, 4, 4)))


@pytest.mark.parametrize("a", [(0, 0, 1), (0, 1, 0), (0, -1, 0), (1, 2, -3)])
def test_rotation_between_is_a_rotation_onto_the_target(a):
    R = rotation_between(a, Y_UP)
    np.testing.assert_allclose(R @ (np.array(a) / np.linalg.norm(a)), Y_UP, atol=1e-12)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)


def test_ground_truth_up_puts_the_ground_truth_z_on_y():
    """A TUM-format scan: the mesh frame is the ground-truth world turned z-up -> y-up, so a floor
    (normal +z in the ground truth) has normal +Y whatever the estimated world was."""
    rng = np.random.default_rng(2)
    gt, A = _poses(rng, 5), _rigid(rng)
    est = np.linalg.inv(A) @ gt
    T, info = gltf_transform(est, dict(enumerate(gt)), "tum")
    M = T @ np.linalg.inv(A)  # ground-truth world -> estimated world -> mesh frame
    np.testing.assert_allclose(M[:3, :3] @ [0, 0, 1], Y_UP, atol=1e-9)
    np.testing.assert_allclose(M[:3, :3] @ [1, 0, 0], [1, 0, 0], atol=1e-9)  # heading kept
    np.testing.assert_allclose(M[:3, 3], 0, atol=1e-9)
    assert info["up_from"].startswith("ground truth")


def test_without_ground_truth_the_cameras_up_goes_to_y():
    """Cameras held level (x horizontal, y down), pitched and rolled up to 10 degrees either way,
    in a world tilted by a known rotation: their mean up is the world's up, mapped to +Y."""
    rng = np.random.default_rng(3)
    tilt = Rotation.from_rotvec([0.4, -0.2, 0.3]).as_matrix()
    base = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])  # columns: x right, y down (-z), z ahead
    poses = []
    for yaw, pitch, roll in rng.uniform(-1, 1, size=(40, 3)) * [np.pi, 0.17, 0.17]:
        R = Rotation.from_euler("z", yaw).as_matrix() @ base @ Rotation.from_euler(
            "xz", [pitch, roll]).as_matrix()
        T = np.eye(4)
        T[:3, :3] = tilt @ R
        poses.append(T)
    up = tilt @ [0, 0, 1]
    assert np.degrees(np.arccos(cameras_up(np.stack(poses)) @ up)) < 2.0
    T, info = gltf_transform(np.stack(poses), {}, "tum")
    assert np.degrees(np.arccos((T[:3, :3] @ up) @ Y_UP)) < 2.0
    assert info["up_from"].startswith("the cameras'")
    T2, _ = gltf_transform(np.stack(poses), dict(enumerate(poses)), "7scenes")  # GT, up unknown
    np.testing.assert_allclose(T2, T)


def _level_cameras(yaws, pitch: float, roll: float = 0.0) -> np.ndarray:
    base = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])  # columns: x right, y down, z ahead
    out = np.tile(np.eye(4), (len(yaws), 1, 1))
    for T, yaw in zip(out, yaws, strict=True):
        T[:3, :3] = (Rotation.from_euler("z", yaw).as_matrix() @ base
                     @ Rotation.from_euler("xz", [pitch, roll]).as_matrix())
    return out


def test_cameras_up_ignores_a_common_pitch():
    """Cameras all looking 35 degrees down at a desk while turning: their mean -y is 35 degrees
    off, but their level x axes give up exactly."""
    poses = _level_cameras(np.linspace(-1.0, 1.0, 30), pitch=-0.61)
    np.testing.assert_allclose(cameras_up(poses), [0, 0, 1], atol=1e-9)
    mean_down = -poses[:, :3, 1].mean(axis=0)
    assert np.degrees(np.arccos(mean_down[2] / np.linalg.norm(mean_down))) > 30


def test_cameras_up_falls_back_to_the_mean_minus_y_when_the_x_axes_do_not_say():
    """One heading only (x axes parallel): up is the mean -y, pitch and all."""
    poses = _level_cameras(np.zeros(5), pitch=-0.3)
    expected = -poses[0, :3, 1]
    np.testing.assert_allclose(cameras_up(poses), expected, atol=1e-9)


def _scan(path, gt: np.ndarray | None, n: int = 4) -> None:
    K = np.array([[50.0, 0, 16], [0, 50, 12], [0, 0, 1]])
    with ScanWriter(path) as w:
        for i in range(n):
            w.write_frame(i, 1.0 + i / 30, np.zeros((24, 32, 3), np.uint8),
                          np.full((24, 32), 1000, np.uint16), K, None if gt is None else gt[i])
        w.add_metadata({"format": "tum"})


@pytest.mark.parametrize("with_gt", [True, False])
def test_every_frame_a_message_names_is_reachable_from_world(tmp_path, with_gt):
    rng = np.random.default_rng(4)
    gt, A = _poses(rng, 4), _rigid(rng)
    est = np.linalg.inv(A) @ gt
    _scan(tmp_path / "scan.mcap", gt if with_gt else None)
    meta = write_trajectory_mcap(tmp_path / "poses.mcap", "refine", 1.0 + np.arange(4) / 30, est,
                                 dict(enumerate(gt)) if with_gt else {})
    scan, poses = messages(tmp_path / "scan.mcap"), messages(tmp_path / "poses.mcap")
    both = scan + poses
    assert named_frames(both) <= reachable(tf_edges(both))
    assert all(len(p) == 1 for p in parents(both).values())  # a tree: one parent per frame
    assert {m.frame_id for t, _, _, m in scan if t in ("/camera/color", "/camera/depth",
                                                      "/camera/calibration")} == {"camera"}
    if with_gt:  # the scan alone places its images; the trajectory file alone places its path
        assert named_frames(scan) <= reachable(tf_edges(scan))
    assert named_frames(poses) <= reachable(tf_edges(poses))
    world = transforms(poses, "world", "refine_world")
    cams = transforms(poses, "refine_world", "camera_refine")
    for i in range(4):
        np.testing.assert_allclose(cams[i], est[i], atol=1e-6)  # the trajectory as given
        expected = gt[i] if with_gt else est[i]  # aligned: the ground-truth camera
        np.testing.assert_allclose(world[i] @ cams[i], expected, atol=1e-6)
    pose_msgs = [m for t, _, _, m in poses if t == "/refine/pose"]
    assert len(pose_msgs) == 4 and {m.frame_id for m in pose_msgs} == {"refine_world"}
    assert meta["aligned_to_ground_truth"] is with_gt


def test_trajectory_mcap_metadata_record(tmp_path):
    from mcap.reader import make_reader

    write_trajectory_mcap(tmp_path / "p.mcap", "slam", [0.0, 0.1], np.stack([np.eye(4)] * 2), {})
    with open(tmp_path / "p.mcap", "rb") as f:
        meta = [m for m in make_reader(f).iter_metadata() if m.name == POSES_METADATA_NAME]
    assert len(meta) == 1 and meta[0].metadata["aligned_to_ground_truth"] == "false"
