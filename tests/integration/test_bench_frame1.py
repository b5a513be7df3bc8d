"""The frame-1 benchmark (bench/bench_frame1.py): its relative-pose error, and one run on a tiny
generated scene."""

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))

import bench_frame1

from tests.helpers import tiny_scene


def _pose(deg: float, t: tuple[float, float, float]) -> np.ndarray:
    a = np.radians(deg)
    T = np.eye(4)
    T[:3, :3] = [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]
    T[:3, 3] = t
    return T


def test_relative_error_is_that_of_the_relative_pose():
    g0, g1 = _pose(10, (1, 2, 3)), _pose(25, (1.5, 2, 3))
    assert bench_frame1.relative_error(g0, g1, g0, g1) == pytest.approx((0, 0), abs=1e-6)
    # the same relative motion from another start: no error
    w = _pose(-40, (5, 0, 1))
    assert bench_frame1.relative_error(w @ g0, w @ g1, g0, g1) == pytest.approx((0, 0), abs=1e-6)
    # frame 1 off by 2 mm along its own x axis and 0.5 degrees about z
    off = g1 @ _pose(0.5, (0.002, 0, 0))
    cm, deg = bench_frame1.relative_error(g0, off, g0, g1)
    assert cm == pytest.approx(0.2, abs=1e-6) and deg == pytest.approx(0.5, abs=1e-6)


def test_a_run_reports_frame_1_as_tracked_and_final(tmp_path):
    scene = tiny_scene(tmp_path, frames=8, width=160, height=120)
    row = bench_frame1.run_case("tiny", {"source": scene}, ["mapping.iters_first=30"],
                                tmp_path / "cache", tmp_path / "work")
    assert row["recipe"] == "base" and row["frames"] == 8
    for key in ("frame1_tracked_cm", "frame1_final_cm", "ate_rmse_cm"):
        assert np.isfinite(row[key]) and 0 <= row[key] < 5, row
    assert 0 <= row["frame1_tracked_deg"] < 2 and 0 <= row["frame1_final_deg"] < 2, row
    assert "| tiny |" in bench_frame1._table([{**row, "scene": "x", "seed": 0}])
