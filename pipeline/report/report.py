"""Evaluation plots (PNG, matplotlib Agg) and the human-readable report (Markdown + one HTML file).

Every plot has labelled axes with units and a legend. Positions are metres in the ground-truth
world frame (the estimate already aligned onto it); times are seconds from the first matched
ground-truth stamp. ``report.html`` is self-contained: the PNGs are embedded as base64 data URIs
and the CSS is inline, so the file can be mailed or archived on its own.
"""

from __future__ import annotations

import base64
import html
import json
import math
from pathlib import Path
from typing import Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from pipeline.report.report_pictures import plot_frames, plot_mesh_views
from pipeline.workspace import ARTIFACTS

__all__ = ["plot_trajectory", "plot_ate", "plot_tracking", "plot_refine_losses",
           "plot_texture_preview", "plot_curves", "write_report", "metric_rows", "write_outputs",
           "headline", "verdict_text"]

_AXES = "xyz"
_DPI = 110


def _view_axes(xyz: np.ndarray) -> tuple[tuple[int, int], tuple[int, int]]:
    """(top, side) pairs of axis indices: top = the two axes of largest extent, side = the
    largest against the smallest."""
    order = np.argsort(-np.ptp(xyz, axis=0), kind="stable")
    return (int(order[0]), int(order[1])), (int(order[0]), int(order[2]))


def _save(fig, path: Path) -> Path:
    path = Path(path)
    fig.tight_layout()
    fig.savefig(path, dpi=_DPI)
    plt.close(fig)
    return path


def _save_panels(fig, axes, path: Path, loc: str = "upper right") -> Path:
    """Grid and legend on every panel, then save."""
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(loc=loc, fontsize=8)
    return _save(fig, path)


def plot_trajectory(path: Path, est_xyz, gt_xyz, title: str = "Trajectory") -> Path:
    """Top and side views of the aligned estimate against the ground truth.

    Args:
        est_xyz: (K, 3) aligned estimated positions, metres; gt_xyz: (K, 3) matched ground truth.
    """
    est, gt = np.asarray(est_xyz, float), np.asarray(gt_xyz, float)
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.6))
    for ax, (a, b), name in zip(axes, _view_axes(gt), ("top view", "side view"), strict=True):
        ax.plot(gt[:, a], gt[:, b], "-", color="0.3", lw=1.6, label="ground truth")
        ax.plot(est[:, a], est[:, b], "-", color="tab:red", lw=1.2, label="estimate (aligned)")
        ax.plot(gt[:1, a], gt[:1, b], "o", color="tab:green", ms=5, label="start")
        ax.set_xlabel(f"{_AXES[a]} [m]")
        ax.set_ylabel(f"{_AXES[b]} [m]")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(f"{title}: {name} ({_AXES[a]}-{_AXES[b]})")
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize=8)
    return _save(fig, path)


def plot_ate(path: Path, t, errors_m, rmse_m: float) -> Path:
    """Absolute trajectory error over time: (K,) seconds and (K,) errors in metres."""
    t, e = np.asarray(t, float), 100.0 * np.asarray(errors_m, float)
    fig, ax = plt.subplots(figsize=(10, 3.4))
    ax.plot(t - t[0], e, color="tab:blue", lw=1.0, label="ATE per frame")
    ax.axhline(100.0 * rmse_m, color="tab:red", ls="--", lw=1.0,
               label=f"RMSE {100.0 * rmse_m:.2f} cm")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("translation error [cm]")
    ax.set_title("Absolute trajectory error over time")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", fontsize=8)
    return _save(fig, path)


def plot_tracking(path: Path, rows: Sequence[dict]) -> Path:
    """Per-frame tracking loss and tracking / mapping time, from the slam stage's ``frames.csv``
    rows (``frame``, ``track_loss``, ``track_ms``, ``map_ms``)."""
    f = np.array([float(r["frame"]) for r in rows])
    loss = np.array([float(r["track_loss"]) for r in rows])
    fig, (ax0, ax1) = plt.subplots(2, 1, figsize=(10, 5.2), sharex=True)
    ok = np.isfinite(loss)
    ax0.plot(f[ok], loss[ok], ".-", color="tab:purple", lw=1.0, label="final tracking loss")
    ax0.set_ylabel("loss [1]")
    ax0.set_title("Per-frame tracking")
    if ok.any() and np.all(loss[ok] > 0) and loss[ok].max() > 10 * loss[ok].min():
        ax0.set_yscale("log")
    for key, colour, label in (("track_ms", "tab:blue", "tracking"),
                               ("map_ms", "tab:orange", "mapping")):
        ax1.plot(f, [float(r[key]) for r in rows], ".-", color=colour, lw=1.0, label=label)
    ax1.set_xlabel("frame [index]")
    ax1.set_ylabel("time per frame [ms]")
    return _save_panels(fig, (ax0, ax1), path)


def plot_curves(path: Path, series: dict, xlabel: str, ylabel: str, title: str,
                logx: bool = False) -> Path:
    """Line plot of named curves: ``series`` maps a legend label to ``(x, y)`` sequences."""
    fig, ax = plt.subplots(figsize=(7.5, 4.6))
    for label, (x, y) in series.items():
        ax.plot(np.asarray(x, float), np.asarray(y, float), "o-", ms=3, lw=1.3, label=label)
    if logx:
        ax.set_xscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    return _save(fig, path)


# ---------------------------------------------------------------------------------------------
# the report


def plot_refine_losses(path: Path, iteration_losses, before, after) -> Path:
    """The refinement's loss: top, the training loss of every iteration (fresh random rays, so it
    is noisy) with the mean per-frame loss before and after; bottom, the per-frame loss on a fixed
    pixel sample before and after refinement. Losses are the weighted training loss, unitless.

    Args:
        iteration_losses: (K,) loss per iteration; before, after: (N,) loss per frame.
    """
    it = np.asarray(iteration_losses, float)
    b, a = np.asarray(before, float), np.asarray(after, float)
    fig, (ax0, ax1) = plt.subplots(2, 1, figsize=(10, 6.0))
    if it.size:
        ax0.plot(np.arange(1, it.size + 1), it, color="tab:blue", lw=0.8,
                 label="training loss (random rays)")
    ax0.axhline(np.nanmean(b), color="tab:red", ls="--", lw=1.0,
                label=f"before: mean per-frame loss {np.nanmean(b):.4g}")
    ax0.axhline(np.nanmean(a), color="tab:green", ls="--", lw=1.0,
                label=f"after: mean per-frame loss {np.nanmean(a):.4g}")
    ax0.set_xlabel("refinement iteration [count]")
    ax0.set_ylabel("loss [1]")
    ax0.set_title(f"Refinement: {it.size} iterations over all frames")
    frames = np.arange(b.size)
    ax1.plot(frames, b, ".-", color="tab:red", lw=1.0, label="before (slam)")
    ax1.plot(frames, a, ".-", color="tab:green", lw=1.0, label="after (refined)")
    ax1.set_xlabel("frame [index]")
    ax1.set_ylabel("loss on fixed pixels [1]")
    ax1.set_title("Per-frame loss before and after refinement")
    return _save_panels(fig, (ax0, ax1), path, loc="best")


def plot_texture_preview(path: Path, atlas, view, title: str) -> Path:
    """The texture atlas beside an orthographic colour view of the textured surface.

    Args:
        atlas: (P, P, 3) uint8 texture image (downscaled); view: (P, P, 3) uint8 splat of the
            texel colours (:func:`spslam.texturing.top_down_view`).
    """
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(11, 5.6))
    ax0.imshow(atlas, interpolation="nearest")
    ax0.set_title(f"texture atlas (downscaled)\n{title}", fontsize=9)
    ax0.set_xlabel("u [preview pixel]")
    ax0.set_ylabel("v [preview pixel, from the top]")
    ax1.imshow(view, interpolation="nearest")
    ax1.set_title("texel colours seen along the scene's thinnest axis\n(orthographic, nearest "
                  "surface in front)", fontsize=9)
    ax1.set_axis_off()
    fig.savefig(path, dpi=_DPI, bbox_inches="tight")  # the two-line titles need the room
    plt.close(fig)
    return Path(path)


def _fmt(v) -> str:
    if isinstance(v, float):
        return "n/a" if not math.isfinite(v) else f"{v:.6g}"
    return "n/a" if v is None else str(v)


def metric_rows(data: dict, prefix: str = "") -> list[tuple[str, str]]:
    """Flatten nested metrics to ``(dotted name, formatted value)`` rows; lists are left out
    (per-frame series belong in the plots and in ``metrics.json``)."""
    rows = []
    for k, v in data.items():
        name = f"{prefix}{k}"
        if isinstance(v, dict):
            rows += metric_rows(v, name + ".")
        elif not isinstance(v, (list, tuple)):
            rows.append((name, _fmt(v)))
    return rows


# The headline rows: (label with unit, section, key, scale to the unit).
_SUMMARY = (
    ("ATE RMSE [cm]", "ate", "rmse", 100.0), ("ATE max [cm]", "ate", "max", 100.0),
    ("RPE translation RMSE [cm]", "rpe", "trans_rmse", 100.0),
    ("RPE rotation RMSE [deg]", "rpe", "rot_rmse", 1.0),
    ("F1 [%]", "reconstruction", "f1_pct", 1.0),
    ("accuracy [cm]", "reconstruction", "accuracy_cm", 1.0),
    ("completion [cm]", "reconstruction", "completion_cm", 1.0),
    ("accuracy within threshold [%]", "reconstruction", "accuracy_ratio_pct", 1.0),
    ("completion within threshold [%]", "reconstruction", "completion_ratio_pct", 1.0),
    ("depth L1 [cm]", "rendering", "depth_l1_cm", 1.0), ("PSNR [dB]", "rendering", "psnr_db", 1.0),
    ("average fps [frames/s]", "run", "average_fps", 1.0),
    ("tracking fps [frames/s]", "run", "tracking_fps", 1.0),
    ("tracking [ms/iteration]", "run", "track_ms_per_iter", 1.0),
    ("mapping [ms/iteration]", "run", "map_ms_per_iter", 1.0),
    ("model size [MB]", "run", "model_mb", 1.0), ("peak RSS [MiB]", "run", "peak_rss_mb", 1.0),
    ("peak GPU memory [MiB]", "run", "peak_gpu_mb", 1.0),
)


def summary_rows(metrics: dict) -> list[tuple[str, str]]:
    """The headline numbers with their units, those that were measured."""
    rows = []
    for label, section, key, scale in _SUMMARY:
        v = (metrics.get(section) or {}).get(key)
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            rows.append((label, _fmt(float(v) * scale)))
    return rows


def _sections(metrics: dict) -> list[tuple[str, list[tuple[str, str]]]]:
    skip = {"series"}
    out = [(k, metric_rows(v)) for k, v in metrics.items() if isinstance(v, dict) and k not in skip]
    top = summary_rows(metrics) + [(k, _fmt(v)) for k, v in metrics.items()
                                   if not isinstance(v, (dict, list)) and k != "schema"]
    return ([("summary", top)] if top else []) + out


def verdict_text(health: dict | None) -> str | None:
    """'suspect: 3 of 30 frames flagged (low_depth 3); frames 4, 5, 6' from the slam stage's
    scan verdict (``metrics["health"]``), None without one."""
    if not health:
        return None
    ids = health.get("flagged_frames") or []
    shown = ", ".join(str(i) for i in ids[:30]) + (f", ... ({len(ids)} in all)"
                                                    if len(ids) > 30 else "")
    return f"{health['verdict']}: {health['reason']}" + (f"; frames {shown}" if ids else "")


def _markdown(metrics: dict, plots: Sequence[Path], title: str) -> str:
    lines = [f"# {title}", ""]
    if verdict_text(metrics.get("health")):
        lines += [f"**Scan verdict: {verdict_text(metrics['health'])}**", ""]
    if metrics.get("warnings"):
        lines += ["## warnings", ""] + [f"- **warning:** {w}" for w in metrics["warnings"]] + [""]
    for name, rows in _sections(metrics):
        lines += [f"## {name}", "", "| metric | value |", "|---|---|"]
        lines += [f"| {k} | {v} |" for k, v in rows] + [""]
    if plots:
        lines += ["## plots", ""] + [f"![{p.stem}]({p.name})" for p in plots] + [""]
    return "\n".join(lines)


_CSS = """body{font-family:system-ui,sans-serif;max-width:1100px;margin:2em auto;color:#222}
h1{font-size:1.6em}h2{font-size:1.2em;margin-top:1.6em;border-bottom:1px solid #ddd}
table{border-collapse:collapse;font-size:.9em}td,th{border:1px solid #ddd;padding:3px 8px;
text-align:left}td.v{font-family:monospace;text-align:right}tr:nth-child(even){background:#f6f6f6}
.warn{color:#a40000;background:#fff3f3;border:1px solid #e0a0a0;padding:.5em 2em}
figure{margin:1em 0}img{max-width:100%;border:1px solid #eee}figcaption{color:#666}"""


def _html(metrics: dict, plots: Sequence[Path], title: str) -> str:
    e = html.escape
    parts = [f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>{e(title)}</title>"
             f"<style>{_CSS}</style></head><body><h1>{e(title)}</h1>"]
    verdict = verdict_text(metrics.get("health"))
    if verdict:
        parts.append(f"<p class='verdict'><b>Scan verdict: {e(verdict)}</b></p>")
    if metrics.get("warnings"):
        items = "".join(f"<li><b>warning:</b> {e(w)}</li>" for w in metrics["warnings"])
        parts.append(f"<h2>warnings</h2><ul class='warn'>{items}</ul>")
    for name, rows in _sections(metrics):
        body = "".join(f"<tr><td>{e(k)}</td><td class='v'>{e(v)}</td></tr>" for k, v in rows)
        parts.append(f"<h2>{e(name)}</h2><table><tr><th>metric</th><th>value</th></tr>"
                     f"{body}</table>")
    if plots:
        parts.append("<h2>plots</h2>")
    for p in plots:
        data = base64.b64encode(Path(p).read_bytes()).decode("ascii")
        parts.append(f"<figure><img alt='{e(p.stem)}' src='data:image/png;base64,{data}'>"
                     f"<figcaption>{e(p.name)}</figcaption></figure>")
    parts.append("</body></html>\n")
    return "\n".join(parts)


def write_report(out_dir: Path, metrics: dict, plots: Sequence[Path],
                 title: str = "spslam-pipeline evaluation",
                 names: tuple[str, str] = ("report.md", "report.html")) -> tuple[Path, Path]:
    """Write ``report.md`` (linking the PNGs next to it) and a self-contained ``report.html``
    (PNGs embedded as data URIs, inline CSS, no external assets) into ``out_dir``.

    Args:
        metrics: nested plain data (``metrics.json``); lists and the ``series`` section are left
            out of the tables.
        plots: PNG files, normally inside ``out_dir``.
    Returns:
        the paths of the Markdown and HTML files.
    """
    out_dir = Path(out_dir)
    plots = [Path(p) for p in plots]
    md, page = out_dir / names[0], out_dir / names[1]
    md.write_text(_markdown(metrics, plots, title))
    page.write_text(_html(metrics, plots, title))
    return md, page


# ---------------------------------------------------------------------------------------------
# the evaluation's output folder (both eval modes)


def _finite(value):
    """NaN / inf to None, recursively (strict JSON)."""
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_finite(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def write_outputs(out_dir: Path, metrics: dict, frame_rows: Sequence[dict] | None = None,
                  pictures: dict | None = None) -> list[Path]:
    """Write ``metrics.json`` (strict JSON: non-finite numbers as null), the PNG plots and the
    report into ``out_dir`` under the ``ARTIFACTS["eval"]`` names; return the files written.

    Args:
        metrics: the result of :func:`pipeline.stages.evaluate.evaluate` (plus ``run`` and
            ``rendering`` in workspace mode); its ``series`` feed the plots.
        frame_rows: the slam stage's ``frames.csv`` rows, for the tracking plot.
        pictures: images that stay out of metrics.json: ``mesh_views`` (the mesh coloured by
            its error, :func:`pipeline.report.report_pictures.plot_mesh_views`) and ``frames``
            (input beside rendering, :func:`pipeline.report.report_pictures.plot_frames`).
    """
    names = ARTIFACTS["eval"]
    out_dir = Path(out_dir)
    s, plots = metrics.get("series", {}), []
    if metrics.get("ate"):
        title = f"Trajectory ({metrics['ate']['protocol']['align']})"
        plots.append(plot_trajectory(out_dir / names["plot_trajectory"], s["est_xyz"],
                                     s["gt_xyz"], title))
        plots.append(plot_ate(out_dir / names["plot_ate"], s["t"], s["ate_m"],
                              metrics["ate"]["rmse"]))
    if frame_rows:
        plots.append(plot_tracking(out_dir / names["plot_tracking"], frame_rows))
    pictures = pictures or {}
    if pictures.get("mesh_views"):
        plots.append(plot_mesh_views(out_dir / names["plot_mesh"], pictures["mesh_views"]))
    if pictures.get("frames"):
        plots.append(plot_frames(out_dir / names["plot_frames"], pictures["frames"]))
    clean = _finite(metrics)
    (out_dir / names["metrics"]).write_text(json.dumps(clean, indent=1, sort_keys=True) + "\n")
    md, page = write_report(out_dir, clean, plots,
                            names=(names["report_md"], names["report_html"]))
    return [out_dir / names["metrics"], md, page, *plots]


def headline(metrics: dict) -> str:
    """One line of the main numbers, for the log."""
    parts = []
    if metrics.get("ate"):
        parts.append(f"ATE RMSE {100 * metrics['ate']['rmse']:.2f} cm "
                     f"({metrics['ate']['matched']} poses)")
    if metrics.get("reconstruction"):
        r = metrics["reconstruction"]
        parts.append(f"F1 {r['f1_pct']:.2f} %, acc {r['accuracy_cm']:.2f} cm, "
                     f"comp {r['completion_cm']:.2f} cm")
    rend = metrics.get("rendering") or {}
    if rend.get("depth_l1_cm") is not None:
        parts.append(f"depth L1 {rend['depth_l1_cm']:.2f} cm, PSNR {rend['psnr_db']:.2f} dB")
    if (metrics.get("health") or {}).get("verdict"):
        parts.append(f"scan verdict {metrics['health']['verdict']}")
    return "; ".join(parts) or "no metrics (no ground truth given)"
