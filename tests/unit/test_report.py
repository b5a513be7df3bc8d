"""Plots and the self-contained report."""

import re

import numpy as np

from pipeline.report import metric_rows, plot_ate, plot_tracking, plot_trajectory, write_report

PNG = b"\x89PNG\r\n\x1a\n"


def _circle(n=50):
    a = np.linspace(0, 2 * np.pi, n)
    gt = np.stack([np.cos(a), 0.1 * np.sin(3 * a), np.sin(a)], 1)
    return gt, gt + 0.01


def _pixels_near(image: np.ndarray, colour: str, tol: int = 60) -> int:
    """How many pixels of an (H, W, 3) uint8 image lie within ``tol`` of ``colour`` (#rrggbb) in
    every channel (thin lines are anti-aliased: a 1-pixel line blends into two rows)."""
    rgb = np.array([int(colour[i:i + 2], 16) for i in (1, 3, 5)])
    return int((np.abs(image[..., :3].astype(int) - rgb).max(axis=-1) <= tol).sum())


def test_plots_draw_their_data(tmp_path):
    """Each plot is a PNG of its figure's size that shows every series in its colour."""
    from PIL import Image

    gt, est = _circle()
    rows = [{"frame": i, "track_loss": 0.1 / (i + 1), "track_ms": 5.0 + i,
             "map_ms": 20.0 * (i % 5 == 0)} for i in range(10)]
    rows[0]["track_loss"] = float("nan")  # the first frame is not tracked
    cases = [  # path, (width, height) in pixels at 110 dpi, colours of the series drawn
        (plot_trajectory(tmp_path / "t.png", est, gt), (1100, 506),
         ("#4d4d4d", "#d62728", "#2ca02c")),          # ground truth, estimate, start
        (plot_ate(tmp_path / "a.png", np.arange(50) * 0.1, np.linspace(0, 0.02, 50), 0.01),
         (1100, 374), ("#1f77b4", "#d62728")),         # per-frame ATE, RMSE line
        (plot_tracking(tmp_path / "k.png", rows), (1100, 572),
         ("#9467bd", "#1f77b4", "#ff7f0e")),           # loss, tracking and mapping times
    ]
    for path, size, colours in cases:
        assert path.read_bytes()[:8] == PNG
        with Image.open(path) as im:
            assert im.size == size, path.name
            image = np.asarray(im.convert("RGB"))
        for colour in colours:
            assert _pixels_near(image, colour) > 20, (path.name, colour)


def test_report_is_self_contained(tmp_path):
    gt, est = _circle()
    png = plot_trajectory(tmp_path / "traj.png", est, gt)
    metrics = {"schema": 1, "ate": {"rmse": 0.0081, "protocol": {"align": "se3"}},
               "rendering": None, "series": {"t": [1.0, 2.0]}, "psnr": float("inf")}
    md, page = write_report(tmp_path, metrics, [png])
    text = page.read_text()
    assert text.startswith("<!DOCTYPE html>") and "<style>" in text
    srcs = re.findall(r"src=['\"]([^'\"]*)", text)
    assert len(srcs) == 1 and all(s.startswith("data:image/png;base64,") for s in srcs)
    assert "href=" not in text and "<h2>ate</h2>" in text and "0.0081" in text
    assert "series" not in text  # per-frame data stays out of the tables
    m = md.read_text()
    assert "## ate" in m and "| protocol.align | se3 |" in m and "![traj](traj.png)" in m


def test_metric_rows_flatten_and_format():
    rows = metric_rows({"a": {"b": 1.23456789, "c": None, "d": [1, 2]}, "e": float("nan")})
    assert rows == [("a.b", "1.23457"), ("a.c", "n/a"), ("e", "n/a")]


def test_summary_rows_have_units_and_skip_missing():
    from pipeline.report import summary_rows

    rows = dict(summary_rows({"ate": {"rmse": 0.0123, "max": 0.05}, "reconstruction": None,
                              "run": {"average_fps": 1.5, "peak_gpu_mb": None}}))
    assert rows == {"ATE RMSE [cm]": "1.23", "ATE max [cm]": "5", "average fps [frames/s]": "1.5"}
