"""The readers against the real recordings in the shared data folder (``SPSLAM_DATA``, default
``../shared/data`` from the repository root). Each test skips, with a reason, when its folder is
absent."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline.sources import detect_format, open_source
from pipeline.sources.images import read_color, read_depth

pytestmark = pytest.mark.shared_data

REPO = Path(__file__).resolve().parents[2]
DATA = Path(os.environ.get("SPSLAM_DATA", REPO.parent / "shared" / "data"))

CASES = [
    # folder, format, frames, (fx, fy, cx, cy), has poses
    ("7scenes-redkitchen-150-199", "7scenes", 50, (585.0, 585.0, 320.0, 240.0), True),
    (
        "shelf-box-50",
        "7scenes",
        50,
        (615.1951904296875, 615.1952514648438, 298.44268798828125, 247.51919555664062),
        True,
    ),
    ("redwood-livingroom1-5", "redwood", 5, (525.0, 525.0, 319.5, 239.5), True),
    ("redwood-livingroom1-5/RGBD", "redwood", 5, (525.0, 525.0, 319.5, 239.5), True),
    ("icl-livingroom1-micro-211", "redwood", 211, (525.0, 525.0, 319.5, 239.5), False),
]


def folder(name: str) -> Path:
    path = DATA / name
    if not path.is_dir():
        pytest.skip(f"real recording {path} is absent (set SPSLAM_DATA)")
    return path


@pytest.mark.parametrize("name, fmt, count, k, has_poses", CASES, ids=[c[0] for c in CASES])
def test_real_recording(name, fmt, count, k, has_poses):
    path = folder(name)
    assert detect_format(path) == fmt
    seq = open_source(path)
    assert seq.format == fmt and seq.num_frames == count
    assert (
        seq.intrinsics.fx,
        seq.intrinsics.fy,
        seq.intrinsics.cx,
        seq.intrinsics.cy,
    ) == pytest.approx(k)
    assert (seq.intrinsics.width, seq.intrinsics.height) == (640, 480)
    frames = list(seq.frames())
    assert len(frames) == count
    assert all((f.pose is not None) == has_poses for f in frames)
    last = frames[-1]
    depth = read_depth(last, seq)
    direct = cv2.imread(str(last.depth_path), cv2.IMREAD_UNCHANGED)
    assert depth.dtype == np.uint16 and depth.shape == (480, 640)
    assert depth[240, 320] == direct[240, 320] and np.array_equal(depth, direct)
    rgb, _ = read_color(last, seq)
    bgr = cv2.imread(str(last.color_path), cv2.IMREAD_COLOR)
    assert np.array_equal(rgb, bgr[:, :, ::-1])


def test_shelf_box_odd_ids_in_timestamps():
    seq = open_source(folder("shelf-box-50"))
    ids = [round(f.timestamp * 30) for f in seq.frames()]
    assert ids == list(range(15, 114, 2))


def test_7scenes_pose_matches_file():
    path = folder("7scenes-redkitchen-150-199")
    frame = next(open_source(path).frames())
    assert frame.depth_path.name == "frame-000150.depth.png"
    expected = np.loadtxt(path / "frame-000150.pose.txt")
    assert np.allclose(frame.pose, expected)


def test_redwood_trajectory_matches_log():
    path = folder("redwood-livingroom1-5")
    frames = list(open_source(path).frames())
    rows = np.loadtxt(path / "RGBD" / "trajectory.log", max_rows=4, skiprows=1)
    assert np.allclose(frames[0].pose, rows[:4])
    assert (
        read_color(frames[0], open_source(path))[1]
        == (path / "RGBD" / "color" / "00000.jpg").read_bytes()
    )
