"""Plots and the self-contained report."""

import re

import numpy as np

from pipeline.report.report import (
    metric_rows,
    plot_ate,
    plot_tracking,
    plot_trajectory,
    write_report,
)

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
    from pipeline.report.report import summary_rows

    rows = dict(summary_rows({"ate": {"rmse": 0.0123, "max": 0.05}, "reconstruction": None,
                              "run": {"average_fps": 1.5, "peak_gpu_mb": None}}))
    assert rows == {"ATE RMSE [cm]": "1.23", "ATE max [cm]": "5", "average fps [frames/s]": "1.5"}


def test_verdict_at_the_top_of_the_report_and_in_the_headline(tmp_path):
    from pipeline.report.report import headline, verdict_text

    health = {"verdict": "suspect", "reason": "2 of 40 frames flagged (off_map 2)",
              "flagged_frames": [7, 8], "counts": {"off_map": 2}}
    text = verdict_text(health)
    assert text == "suspect: 2 of 40 frames flagged (off_map 2); frames 7, 8"
    assert verdict_text(None) is None
    many = dict(health, flagged_frames=list(range(40)))
    assert verdict_text(many).endswith("frames 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, "
                                       "15, 16, 17, 18, 19, 20, 21, 22, 23, 24, 25, 26, 27, 28, "
                                       "29, ... (40 in all)")
    md, page = write_report(tmp_path, {"health": health, "ate": {"rmse": 0.01}}, [])
    lines = md.read_text().splitlines()
    assert lines[2] == f"**Scan verdict: {text}**"  # under the title, before every table
    assert "| verdict | suspect |" in md.read_text() and "| counts.off_map | 2 |" in md.read_text()
    page_text = page.read_text()
    assert page_text.index("Scan verdict: suspect") < page_text.index("<h2>")
    assert headline({"health": health}) == "scan verdict suspect"
    md, _ = write_report(tmp_path, {"ate": {"rmse": 0.01}}, [])
    assert "verdict" not in md.read_text()
