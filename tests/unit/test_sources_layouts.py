"""Unit tests of the numbered-file readers: Replica, ScanNet, 7-Scenes, Neural RGB-D, Redwood.
Fixtures are tiny images written with cv2 into tmp_path."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline.errors import InputError
from pipeline.sources import detect_format, open_source
from pipeline.sources.base import Intrinsics
from pipeline.sources.images import read_color, read_depth

W, H = 16, 12


def write_image(
    path: Path, w: int = W, h: int = H, depth: bool = False, seed: int = 0
) -> np.ndarray:
    """Write a random colour (uint8 BGR on disk) or depth (uint16) image; returns what was
    written."""
    path.parent.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    img = (
        rng.integers(1, 65535, (h, w), dtype=np.uint16)
        if depth
        else rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    )
    assert cv2.imwrite(str(path), img)
    return img


def pose(k: int) -> np.ndarray:
    """A rigid camera-to-world: rotation about y by 0.1 k rad, translation (k, 2k, 3k)."""
    c, s = np.cos(0.1 * k), np.sin(0.1 * k)
    return np.array([[c, 0, s, k], [0, 1, 0, 2 * k], [-s, 0, c, 3 * k], [0, 0, 0, 1.0]])


def write_matrix(path: Path, m: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(" ".join(f"{v:.12g}" for v in row) for row in m) + "\n")


# ------------------------------------------------------------------------ Replica


def make_replica(root: Path, n: int = 3) -> Path:
    for k in range(n):
        write_image(root / "results" / f"frame{k:06d}.jpg", seed=k)
        write_image(root / "results" / f"depth{k:06d}.png", depth=True, seed=k)
    (root / "traj.txt").write_text(
        "".join(" ".join(f"{v:.12g}" for v in pose(k).ravel()) + "\n" for k in range(n))
    )
    (root.parent / "cam_params.json").write_text(
        json.dumps(
            {
                "camera": {
                    "w": W,
                    "h": H,
                    "fx": 8.0,
                    "fy": 8.0,
                    "cx": 7.5,
                    "cy": 5.5,
                    "scale": 6553.5,
                }
            }
        )
    )
    return root


def test_replica(tmp_path):
    root = make_replica(tmp_path / "office0")
    assert detect_format(root) == "replica"
    seq = open_source(root)
    assert seq.num_frames == 3 and seq.depth_scale == 6553.5
    assert seq.intrinsics == Intrinsics(8.0, 8.0, 7.5, 5.5, W, H)
    frames = list(seq.frames())
    assert np.allclose(frames[2].pose, pose(2))
    rgb, data = read_color(frames[0], seq)
    assert data is not None and rgb.shape == (H, W, 3)


def test_replica_default_intrinsics(tmp_path):
    root = make_replica(tmp_path / "office0")
    (tmp_path / "cam_params.json").unlink()
    assert open_source(root, fmt="replica").intrinsics == Intrinsics(
        600, 600, 599.5, 339.5, 1200, 680
    )


@pytest.mark.parametrize(
    "text, match",
    [
        ("1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1\n1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 y\n", "line 2"),
        ("1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1\n", "has 1 poses but frame 2 needs one"),
    ],
)
def test_replica_bad_traj(tmp_path, text, match):
    root = make_replica(tmp_path / "office0")
    (root / "traj.txt").write_text(text)
    with pytest.raises(InputError, match=match) as info:
        open_source(root, fmt="replica")
    assert info.value.path.endswith("traj.txt")


def test_replica_missing_partner_and_bad_cam_params(tmp_path):
    root = make_replica(tmp_path / "office0")
    (root / "results" / "frame000001.jpg").unlink()
    with pytest.raises(InputError, match="no matching colour image") as info:
        open_source(root, fmt="replica")
    assert info.value.path.endswith("depth000001.png")
    (tmp_path / "cam_params.json").write_text('{"camera": {"w": 16}}')
    with pytest.raises(InputError, match="malformed intrinsics"):
        open_source(root, fmt="replica")


# ------------------------------------------------------------------------ ScanNet


def make_scannet(root: Path, ids=(0, 2, 10)) -> Path:
    for k in ids:
        write_image(root / "color" / f"{k}.jpg", w=2 * W, h=2 * H, seed=k)
        write_image(root / "depth" / f"{k}.png", depth=True, seed=k)
        write_matrix(root / "pose" / f"{k}.txt", pose(k))
    k4 = np.eye(4)
    k4[:3, :3] = np.array([[9.0, 0, 8.0], [0, 9.5, 6.0], [0, 0, 1]])
    write_matrix(root / "intrinsic" / "intrinsic_depth.txt", k4)
    return root


def test_scannet(tmp_path):
    root = make_scannet(tmp_path / "scene0000_00")
    write_matrix(root / "pose" / "2.txt", np.full((4, 4), -np.inf))
    assert detect_format(root) == "scannet"
    seq = open_source(root)
    assert seq.color_resize and seq.depth_scale == 1000.0
    assert seq.intrinsics == Intrinsics(9.0, 9.5, 8.0, 6.0, W, H)
    frames = list(seq.frames())
    assert [f.depth_path.name for f in frames] == ["0.png", "2.png", "10.png"]
    assert frames[1].pose is None and np.allclose(frames[2].pose, pose(10))
    assert frames[2].timestamp == pytest.approx(10 / 30)
    rgb, data = read_color(frames[0], seq)
    assert rgb.shape == (H, W, 3) and data is None


def test_scannet_missing_intrinsics_and_bad_pose(tmp_path):
    root = make_scannet(tmp_path / "scene")
    (root / "pose" / "2.txt").write_text("1 0 0 0\n0 1 0 0\n0 0 1 0\n")
    with pytest.raises(InputError, match="4x4") as info:
        open_source(root, fmt="scannet")
    assert info.value.path.endswith("2.txt")
    (root / "intrinsic" / "intrinsic_depth.txt").unlink()
    with pytest.raises(InputError, match="missing"):
        open_source(root, fmt="scannet")


# ------------------------------------------------------------------------ 7-Scenes


def make_7scenes(root: Path, ids=(15, 17, 21)) -> Path:
    for k in ids:
        write_image(root / f"frame-{k:06d}.color.png", seed=k)
        write_image(root / f"frame-{k:06d}.depth.png", depth=True, seed=k)
        write_matrix(root / f"frame-{k:06d}.pose.txt", pose(k))
    return root


def test_7scenes_noncontiguous_ids_and_default_intrinsics(tmp_path):
    root = make_7scenes(tmp_path / "shelf")
    assert detect_format(root) == "7scenes"
    seq = open_source(root)
    assert seq.depth_invalid == (0, 65535) and seq.num_frames == 3
    assert seq.intrinsics == Intrinsics(585, 585, 320, 240, W, H)
    frames = list(seq.frames())
    assert [f.index for f in frames] == [0, 1, 2]
    assert [round(f.timestamp * 30) for f in frames] == [15, 17, 21]
    assert np.allclose(frames[1].pose, pose(17))
    assert np.array_equal(
        read_depth(frames[2], seq), cv2.imread(str(frames[2].depth_path), cv2.IMREAD_UNCHANGED)
    )


def test_7scenes_k_file_and_errors(tmp_path):
    root = make_7scenes(tmp_path / "shelf")
    write_matrix(root / "intrinsics.K.txt", np.array([[7.0, 0, 8], [0, 7.5, 6], [0, 0, 1]]))
    assert open_source(root, fmt="7scenes").intrinsics == Intrinsics(7.0, 7.5, 8, 6, W, H)
    write_matrix(root / "intrinsics.K.txt", np.array([[-7.0, 0, 8], [0, 7.5, 6], [0, 0, 1]]))
    with pytest.raises(InputError, match="non-positive focal"):
        open_source(root, fmt="7scenes")
    (root / "intrinsics.K.txt").unlink()
    write_image(root / "frame-000017.depth.png", w=W + 2, depth=True)
    seq = open_source(root, fmt="7scenes")
    with pytest.raises(InputError, match="depth size 18x12 differs"):
        read_depth(list(seq.frames())[1], seq)


def test_7scenes_colour_depth_size_mismatch(tmp_path):
    root = make_7scenes(tmp_path / "s")
    write_image(root / "frame-000015.color.png", w=W * 2, h=H * 2)
    seq = open_source(root, fmt="7scenes")
    with pytest.raises(InputError, match="colour size 32x24 differs from depth size 16x12") as info:
        read_color(next(seq.frames()), seq)
    assert info.value.path.endswith("frame-000015.color.png")


def test_7scenes_jpeg_colour(tmp_path):
    """12-Scenes-style JPEG colour: read through cv2, the JPEG bytes kept for the MCAP; a frame with
    both kinds reads the PNG."""
    root = tmp_path / "jpg"
    rgb = np.zeros((H, W, 3), np.uint8)
    rgb[:, : W // 2] = (20, 120, 220)  # BGR on disk; flat halves survive JPEG almost exactly
    root.mkdir()
    for k in (3, 4):
        assert cv2.imwrite(str(root / f"frame-{k:06d}.color.jpg"), rgb)
        write_image(root / f"frame-{k:06d}.depth.png", depth=True, seed=k)
    assert detect_format(root) == "7scenes"
    seq = open_source(root)
    frames = list(seq.frames())
    assert [f.color_path.name for f in frames] == ["frame-000003.color.jpg",
                                                   "frame-000004.color.jpg"]
    got, data = read_color(frames[0], seq)
    want = cv2.cvtColor(cv2.imread(str(frames[0].color_path)), cv2.COLOR_BGR2RGB)
    assert np.array_equal(got, want) and data == frames[0].color_path.read_bytes()
    assert np.abs(got[2, 1].astype(int) - (220, 120, 20)).max() <= 3
    png = write_image(root / "frame-000004.color.png", seed=9)
    frames = list(open_source(root).frames())
    assert frames[1].color_path.name == "frame-000004.color.png"
    got, data = read_color(frames[1], seq)
    assert np.array_equal(got, png[..., ::-1]) and data is None


def test_7scenes_depth_without_any_colour(tmp_path):
    for k in (0, 1):
        write_image(tmp_path / f"frame-{k:06d}.depth.png", depth=True, seed=k)
    (tmp_path / "frame-000000.color.bmp").write_bytes(b"x")
    with pytest.raises(InputError,
                       match="neither frame-\\*.color.png nor frame-\\*.color.jpg") as info:
        open_source(tmp_path, fmt="7scenes")
    assert info.value.path == str(tmp_path)


def test_empty_folder_is_an_empty_sequence(tmp_path):
    with pytest.raises(InputError, match="empty sequence"):
        open_source(tmp_path, fmt="7scenes")


# ------------------------------------------------------------------------ Neural RGB-D


def make_neuralrgbd(root: Path, n: int = 3, depth_dir: str = "depth_filtered") -> Path:
    for k in range(n):
        write_image(root / "images" / f"img{k}.png", seed=k)
        write_image(root / depth_dir / f"depth{k}.png", depth=True, seed=k)
    (root / "poses.txt").write_text(
        "".join(
            "\n".join(" ".join(f"{v:.12g}" for v in row) for row in pose(k)) + "\n"
            for k in range(n)
        )
    )
    (root / "focal.txt").write_text("12.5\n")
    return root


def test_neuralrgbd_converts_opengl_poses(tmp_path):
    root = make_neuralrgbd(tmp_path / "kitchen")
    assert detect_format(root) == "neuralrgbd"
    seq = open_source(root)
    assert seq.intrinsics == Intrinsics(12.5, 12.5, W / 2, H / 2, W, H)
    frames = list(seq.frames())
    expected = pose(1) @ np.diag([1.0, -1, -1, 1])
    assert np.allclose(frames[1].pose, expected)
    assert np.allclose(frames[1].pose[:3, 3], pose(1)[:3, 3])  # camera centre unchanged
    assert "diag(1, -1, -1, 1)" in seq.extra["pose_convention"]


def test_neuralrgbd_depth_dir_nan_pose_and_bad_focal(tmp_path):
    root = make_neuralrgbd(tmp_path / "k", depth_dir="depth")
    lines = (root / "poses.txt").read_text().splitlines()
    lines[4:8] = ["nan nan nan nan"] * 4
    (root / "poses.txt").write_text("\n".join(lines) + "\n")
    frames = list(open_source(root, fmt="neuralrgbd").frames())
    assert frames[1].pose is None and frames[2].pose is not None
    (root / "focal.txt").write_text("12 13\n")
    with pytest.raises(InputError, match="one focal length"):
        open_source(root, fmt="neuralrgbd")


# ------------------------------------------------------------------------ Redwood


def make_redwood(root: Path, n: int = 3, color_dir: str = "color") -> Path:
    data = root / "RGBD"
    for k in range(n):
        write_image(data / color_dir / f"{k:05d}.jpg", seed=k)
        write_image(data / "depth" / f"{k:05d}.png", depth=True, seed=k)
    blocks = [
        f"{k} {k} {k + 1}\n" + "\n".join(" ".join(f"{v:.12g}" for v in r) for r in pose(k))
        for k in range(n)
    ]
    (data / "trajectory.log").write_text("\n".join(blocks) + "\n")
    # column-major: fx, 0, 0, 0, fy, 0, cx, cy, 1
    (root / "camera_primesense.json").write_text(
        json.dumps(
            {"width": W, "height": H, "intrinsic_matrix": [9.0, 0, 0, 0, 9.5, 0, 7.0, 5.0, 1]}
        )
    )
    return root


@pytest.mark.parametrize("sub", ["", "RGBD"])
def test_redwood_root_or_rgbd_folder(tmp_path, sub):
    root = make_redwood(tmp_path / "livingroom")
    path = root / sub if sub else root
    assert detect_format(path) == "redwood"
    seq = open_source(path)
    assert seq.intrinsics == Intrinsics(9.0, 9.5, 7.0, 5.0, W, H)
    frames = list(seq.frames())
    assert len(frames) == 3 and np.allclose(frames[2].pose, pose(2))
    assert read_color(frames[0], seq)[1] is not None


def test_redwood_image_folder_without_trajectory(tmp_path):
    root = make_redwood(tmp_path / "icl", color_dir="image")
    (root / "RGBD" / "trajectory.log").unlink()
    (root / "camera_primesense.json").unlink()
    seq = open_source(root / "RGBD")
    assert seq.intrinsics == Intrinsics(525, 525, 319.5, 239.5, 640, 480)
    assert all(f.pose is None for f in seq.frames())


def test_redwood_bad_inputs(tmp_path):
    root = make_redwood(tmp_path / "lr")
    log = root / "RGBD" / "trajectory.log"
    lines = log.read_text().splitlines()
    log.write_text("\n".join(lines[:5] + ["x y z"] + lines[6:]) + "\n")
    with pytest.raises(InputError, match="malformed header"):
        open_source(root, fmt="redwood")
    log.write_text("\n".join(lines[:7]) + "\n")
    with pytest.raises(InputError, match="incomplete pose"):
        open_source(root, fmt="redwood")
    (root / "camera_primesense.json").write_text(
        '{"width": 16, "height": 12, "intrinsic_matrix": [1, 2]}'
    )
    with pytest.raises(InputError, match="malformed intrinsics"):
        open_source(root, fmt="redwood")
    with pytest.raises(InputError, match="missing color"):
        open_source(tmp_path, fmt="redwood")


# ------------------------------------------------------------- real frames (MIT, tests/data)

REDWOOD = Path(__file__).resolve().parents[1] / "data" / "redwood-livingroom1-2"


def test_redwood_real_frames():
    seq = open_source(REDWOOD)
    assert seq.format == "redwood" and seq.num_frames == 2
    assert seq.intrinsics == Intrinsics(525.0, 525.0, 319.5, 239.5, 640, 480)
    frames = list(seq.frames())
    assert np.allclose(
        frames[1].pose[:3, 3], [-0.31035872146799454, 0.5963093994288613, 2.126036136362892]
    )
    depth = read_depth(frames[1], seq)
    assert np.array_equal(
        depth, cv2.imread(str(REDWOOD / "RGBD" / "depth" / "00001.png"), cv2.IMREAD_UNCHANGED)
    )
    rgb, data = read_color(frames[0], seq)
    assert (
        rgb.shape == (480, 640, 3)
        and data == (REDWOOD / "RGBD" / "color" / "00000.jpg").read_bytes()
    )
