"""Unit tests of pipeline.sources: shared helpers, image decoding, format detection and the TUM
reader. Fixtures are tiny images written with cv2 into tmp_path."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipeline.errors import InputError
from pipeline.sources import FORMATS, common, detect_format, open_source
from pipeline.sources.base import Intrinsics, SourceFrame, SourceSequence
from pipeline.sources.images import read_color, read_depth

W, H = 16, 12


def write_color(path: Path, w: int = W, h: int = H, seed: int = 0, channels: int = 3) -> np.ndarray:
    """Write a random colour image; returns it as RGB (or RGBA) uint8."""
    path.parent.mkdir(parents=True, exist_ok=True)
    rgb = np.random.default_rng(seed).integers(0, 256, (h, w, channels), dtype=np.uint8)
    assert cv2.imwrite(str(path), rgb[:, :, [2, 1, 0] + ([3] if channels == 4 else [])])
    return rgb


def write_depth(path: Path, w: int = W, h: int = H, seed: int = 0) -> np.ndarray:
    """Write a random uint16 depth PNG; returns it."""
    path.parent.mkdir(parents=True, exist_ok=True)
    depth = np.random.default_rng(seed).integers(0, 65536, (h, w), dtype=np.uint16)
    assert cv2.imwrite(str(path), depth)
    return depth


def make_tum(root: Path, rgb_t=(1.0, 1.033, 1.066), depth_t=(1.005, 1.04, 1.07, 5.0),
             intrinsics=True) -> Path:
    """A TUM-layout folder with 16x12 images and a ground truth at 100 Hz."""
    root.mkdir(parents=True, exist_ok=True)
    rgb_lines = ["# color images", "# timestamp filename"]
    for k, t in enumerate(rgb_t):
        write_color(root / "rgb" / f"{t:.6f}.png", seed=k)
        rgb_lines.append(f"{t:.6f} rgb/{t:.6f}.png")
    depth_lines = ["# depth maps"]
    for k, t in enumerate(depth_t):
        write_depth(root / "depth" / f"{t:.6f}.png", seed=k)
        depth_lines.append(f"{t:.6f} depth/{t:.6f}.png")
    (root / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (root / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    gt = ["# timestamp tx ty tz qx qy qz qw"]
    for k in range(100, 120):
        q = Rotation.from_euler("z", [[k * 0.01]]).as_quat()[0]
        gt.append(f"{k / 100:.4f} {k} 0 0 {q[0]} {q[1]} {q[2]} {q[3]}")
    (root / "groundtruth.txt").write_text("\n".join(gt) + "\n")
    if intrinsics:
        (root / "intrinsics.json").write_text(json.dumps({"fx": 10, "fy": 11, "cx": 7.5, "cy": 5.5,
                                                          "width": W, "height": H}))
    return root


def seq_for(root: Path, w: int = W, h: int = H, color_resize: bool = False) -> SourceSequence:
    return SourceSequence("test", root, Intrinsics(10, 10, w / 2, h / 2, w, h), 1000.0,
                          lambda: iter([]), 0, color_resize=color_resize)


# ------------------------------------------------------------------------ common helpers


def test_nearest_index():
    times = np.array([0.0, 0.1, 0.2])
    assert common.nearest_index(times, 0.14, 0.05) == 1
    assert common.nearest_index(times, 0.16, 0.05) == 2
    assert common.nearest_index(times, 0.5, 0.05) is None
    assert common.nearest_index(np.zeros(0), 0.0, 1.0) is None


def test_numbered_files_sort_numerically(tmp_path):
    for n in (10, 2, 1):
        (tmp_path / f"{n}.png").write_bytes(b"")
    (tmp_path / "x.png").write_bytes(b"")
    assert list(common.numbered_files(tmp_path, r"(\d+)\.png")) == [1, 2, 10]


def test_read_pose_blocks_reports_line_numbers(tmp_path):
    path = tmp_path / "poses.txt"
    path.write_text("1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n1 0 0 0\n0 1 0 x\n0 0 1 0\n0 0 0 1\n")
    with pytest.raises(InputError, match="line 6"):
        common.read_pose_blocks(path, 4)
    path.write_text("1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1\n1 0 0\n")
    with pytest.raises(InputError, match="line 2: expected 16 numbers"):
        common.read_pose_blocks(path, 1)


def test_as_pose_rejects_non_rigid_and_marks_nonfinite(tmp_path):
    assert common.as_pose(np.full((4, 4), -np.inf), tmp_path) is None
    assert np.array_equal(common.as_pose(np.eye(4), tmp_path), np.eye(4))
    bad = np.eye(4)
    bad[3, 0] = 1
    with pytest.raises(InputError, match="bottom row"):
        common.as_pose(bad, tmp_path)
    with pytest.raises(InputError, match="orthonormal"):
        common.as_pose(np.diag([2.0, 1, 1, 1]), tmp_path)


@pytest.mark.parametrize("values, match", [
    ((0, 10, 1, 1, 8, 6), "non-positive focal"),
    ((10, -1, 1, 1, 8, 6), "non-positive focal"),
    ((10, 10, 1, 1, 0, 6), "image size"),
    (("a", 10, 1, 1, 8, 6), "not numbers"),
    ((float("nan"), 10, 1, 1, 8, 6), "non-finite"),
])
def test_make_intrinsics_validates(tmp_path, values, match):
    with pytest.raises(InputError, match=match):
        common.make_intrinsics(tmp_path / "k.txt", *values)


def test_read_matrix_counts_numbers(tmp_path):
    path = tmp_path / "k.txt"
    path.write_text("1 0 2\n0 1 3\n")
    with pytest.raises(InputError, match="3x3"):
        common.read_matrix(path, 3, 3)
    with pytest.raises(InputError, match="missing"):
        common.read_matrix(tmp_path / "none.txt", 3, 3)


# ------------------------------------------------------------------------ images


def test_read_color_png_is_rgb_without_bytes(tmp_path):
    rgb = write_color(tmp_path / "c.png")
    out, data = read_color(SourceFrame(0, 0.0, color_path=tmp_path / "c.png"), seq_for(tmp_path))
    assert out.dtype == np.uint8 and out.shape == (H, W, 3)
    assert np.array_equal(out, rgb) and data is None


def test_read_color_jpeg_keeps_bytes(tmp_path):
    write_color(tmp_path / "c.jpg")
    out, data = read_color(SourceFrame(0, 0.0, color_path=tmp_path / "c.jpg"), seq_for(tmp_path))
    assert out.shape == (H, W, 3) and data == (tmp_path / "c.jpg").read_bytes()


def test_read_color_drops_alpha_and_expands_grey_and_16bit(tmp_path):
    rgba = write_color(tmp_path / "a.png", channels=4)
    out, _ = read_color(SourceFrame(0, 0.0, color_path=tmp_path / "a.png"), seq_for(tmp_path))
    assert np.array_equal(out, rgba[:, :, :3])
    grey = np.arange(W * H, dtype=np.uint8).reshape(H, W)
    cv2.imwrite(str(tmp_path / "g.png"), grey)
    out, _ = read_color(SourceFrame(0, 0.0, color_path=tmp_path / "g.png"), seq_for(tmp_path))
    assert out.shape == (H, W, 3) and np.array_equal(out[:, :, 1], grey)
    cv2.imwrite(str(tmp_path / "w.png"), np.full((H, W, 3), 65535, np.uint16))
    out, _ = read_color(SourceFrame(0, 0.0, color_path=tmp_path / "w.png"), seq_for(tmp_path))
    assert out.dtype == np.uint8 and out.min() == 255


def test_read_color_resize_when_allowed(tmp_path):
    write_color(tmp_path / "c.jpg", w=2 * W, h=2 * H)
    frame = SourceFrame(0, 0.0, color_path=tmp_path / "c.jpg")
    with pytest.raises(InputError, match="colour size 32x24 differs from depth size 16x12"):
        read_color(frame, seq_for(tmp_path))
    out, data = read_color(frame, seq_for(tmp_path, color_resize=True))
    assert out.shape == (H, W, 3) and data is None


def test_read_depth_roundtrip_and_array(tmp_path):
    depth = write_depth(tmp_path / "d.png")
    seq = seq_for(tmp_path)
    from_file = read_depth(SourceFrame(0, 0.0, depth_path=tmp_path / "d.png"), seq)
    assert np.array_equal(from_file, depth)
    assert np.array_equal(read_depth(SourceFrame(0, 0.0, depth_array=depth), seq), depth)


@pytest.mark.parametrize("image, match", [
    (np.zeros((H, W), np.uint8), "16-bit"),
    (np.zeros((H, W, 3), np.uint16), "one channel"),
    (np.zeros((H + 1, W), np.uint16), "depth size 16x13 differs"),
])
def test_read_depth_rejects_wrong_dtype_channels_size(tmp_path, image, match):
    cv2.imwrite(str(tmp_path / "d.png"), image)
    with pytest.raises(InputError, match=match) as info:
        read_depth(SourceFrame(0, 0.0, depth_path=tmp_path / "d.png"), seq_for(tmp_path))
    assert info.value.path == str(tmp_path / "d.png")


@pytest.mark.parametrize("name", ["d.png", "c.jpg"])
def test_truncated_or_missing_images_are_errors(tmp_path, name):
    path = tmp_path / name
    write_depth(path) if name.endswith("png") else write_color(path)
    path.write_bytes(path.read_bytes()[: len(path.read_bytes()) // 2])
    frame = SourceFrame(0, 0.0, color_path=path, depth_path=path)
    reader = read_depth if name.endswith("png") else read_color
    with pytest.raises(InputError, match="cannot decode image"):
        reader(frame, seq_for(tmp_path))
    path.unlink()
    with pytest.raises(InputError, match="missing image"):
        reader(frame, seq_for(tmp_path))


def test_garbage_image_is_an_error(tmp_path):
    (tmp_path / "x.png").write_bytes(b"not an image at all")
    with pytest.raises(InputError, match="cannot decode image"):
        read_color(SourceFrame(0, 0.0, color_path=tmp_path / "x.png"), seq_for(tmp_path))


# ------------------------------------------------------------------------ detection, dispatch


def test_detect_format_errors(tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        detect_format(tmp_path / "nope")
    with pytest.raises(InputError, match="no known dataset layout"):
        detect_format(tmp_path)
    with pytest.raises(InputError, match="unknown format"):
        open_source(tmp_path, fmt="kitti")
    assert len(FORMATS) == 7


# ------------------------------------------------------------------------ TUM


def test_tum_association_poses_and_intrinsics(tmp_path):
    root = make_tum(tmp_path / "scene")
    assert detect_format(root) == "tum"
    seq = open_source(root, max_time_diff=0.02)
    assert seq.format == "tum" and seq.num_frames == 3 and seq.depth_scale == 5000.0
    assert seq.intrinsics == Intrinsics(10.0, 11.0, 7.5, 5.5, W, H)
    frames = list(seq.frames())
    assert [f.index for f in frames] == [0, 1, 2]
    assert [f.timestamp for f in frames] == pytest.approx([1.0, 1.033, 1.066])
    assert [f.depth_path.name for f in frames] == ["1.005000.png", "1.040000.png", "1.070000.png"]
    # pose of t=1.033 is the ground truth at t=1.03: translation x=103, yaw 1.03 rad
    assert frames[1].pose[0, 3] == 103
    assert np.allclose(frames[1].pose[:3, :3], Rotation.from_euler("z", [[1.03]]).as_matrix()[0])
    assert np.array_equal(read_depth(frames[0], seq),
                          cv2.imread(str(frames[0].depth_path), cv2.IMREAD_UNCHANGED))
    assert root / "groundtruth.txt" in seq.files and frames[2].color_path in seq.files
    assert len(list(seq.frames())) == 3  # re-iterable


def test_tum_freiburg_intrinsics_and_missing_pose(tmp_path):
    root = make_tum(tmp_path / "rgbd_dataset_freiburg2_xyz", rgb_t=(1.0, 9.0), depth_t=(1.0, 9.0),
                    intrinsics=False)
    seq = open_source(root, fmt="tum")
    assert seq.intrinsics == Intrinsics(520.9, 521.0, 325.1, 249.7, 640, 480)
    frames = list(seq.frames())
    assert frames[0].pose is not None and frames[1].pose is None  # no ground truth near t=9


def _break(root: Path, what: str) -> None:
    if what == "no rgb.txt":
        (root / "rgb.txt").unlink()
    elif what == "missing image":
        (root / "rgb" / "1.033000.png").unlink()
    elif what == "bad json":
        (root / "intrinsics.json").write_text("{fx: 1")
    elif what == "zero focal":
        bad = {"fx": 0, "fy": 1, "cx": 1, "cy": 1, "width": W, "height": H}
        (root / "intrinsics.json").write_text(json.dumps(bad))
    elif what == "no intrinsics":
        (root / "intrinsics.json").unlink()
    elif what == "bad gt":
        (root / "groundtruth.txt").write_text("# c\n1.0 0 0 0 0 0 0 1\n1.1 0 0 zero 0 0 0 1\n")
    elif what == "no association":
        (root / "depth.txt").write_text("5.0 depth/5.000000.png\n")
    elif what == "empty":
        (root / "rgb.txt").write_text("# nothing\n")
    elif what == "bad timestamp":
        (root / "rgb.txt").write_text("abc rgb/1.000000.png\n")


@pytest.mark.parametrize("what, file, match", [
    ("no rgb.txt", "rgb.txt", "missing"),
    ("missing image", "1.033000.png", "does not exist"),
    ("bad json", "intrinsics.json", "unparsable JSON"),
    ("zero focal", "intrinsics.json", "non-positive focal"),
    ("no intrinsics", "scene", "missing intrinsics"),
    ("bad gt", "groundtruth.txt", "line 3"),
    ("no association", "depth.txt", "no depth timestamp within"),
    ("empty", "rgb.txt", "empty sequence"),
    ("bad timestamp", "rgb.txt", "line 1"),
])
def test_tum_bad_input(tmp_path, what, file, match):
    root = make_tum(tmp_path / "scene")
    _break(root, what)
    with pytest.raises(InputError, match=match) as info:
        open_source(root, fmt="tum")
    assert Path(info.value.path).name == file


def test_tum_missing_folder(tmp_path):
    with pytest.raises(InputError, match="missing"):
        open_source(tmp_path / "absent", fmt="tum")
