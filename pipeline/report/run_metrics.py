"""Run metrics of a workspace: time and memory per stage (from the manifest), per-iteration costs
and frame rates (from the slam stage's ``frames.csv``), and the size of the scene model.

:func:`read_frame_rows` reads ``frames.csv``; the other functions read only the plain data they
are given and return plain data.
"""

from __future__ import annotations

import csv
from pathlib import Path

from pipeline.errors import InputError

__all__ = ["read_frame_rows", "stage_costs", "loop_costs", "model_size", "DEFINITIONS"]

DEFINITIONS = {
    "track_ms_per_iter": "sum of tracking ms / sum of tracking iterations over all frames",
    "map_ms_per_iter": "sum of mapping ms / sum of mapping iterations, first frame excluded "
                       "(its longer initial mapping)",
    "tracking_fps": "frames / total tracking time (sum of per-frame tracking ms)",
    "average_fps": "frames / wall time of the slam stage (tracking, mapping, I/O, everything)",
    "model_mb": "parameters of the saved model (voxel embeddings + tri-plane features + "
                "decoders) x 4 bytes (float32) / 1e6; model_volume_mb, model_triplane_mb and "
                "model_decoders_mb are its parts",
    "peak_rss_mb": "peak resident memory of the process that ran the stage, MiB (cumulative "
                   "when stages share one process)",
}

_FLOAT_COLUMNS = ("track_loss", "track_ms", "map_ms", "map_loss")
_INT_COLUMNS = ("frame", "track_iters", "map_iters", "voxels")


def read_frame_rows(path: Path) -> list[dict]:
    """Rows of ``frames.csv`` with numeric columns converted; InputError when malformed."""
    path = Path(path)
    try:
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))
        for r in rows:
            for k in _FLOAT_COLUMNS:
                r[k] = float(r[k])
            for k in _INT_COLUMNS:
                r[k] = int(r[k])
    except OSError as e:
        raise InputError(path, f"unreadable ({e.strerror})") from None
    except (KeyError, ValueError, TypeError) as e:
        raise InputError(path, f"malformed per-frame stats ({e})") from None
    return rows


def stage_costs(manifest: dict) -> dict:
    """``{stage: {wall_s, cpu_s, peak_rss_mb}}`` of the done stages, plus the overall peak RSS."""
    stages = {}
    for name, rec in manifest.get("stages", {}).items():
        if rec.get("status") == "done":
            stages[name] = {k: rec.get(k) for k in ("wall_s", "cpu_s", "peak_rss_mb")}
    rss = [v["peak_rss_mb"] for v in stages.values() if v["peak_rss_mb"] is not None]
    return {"stages": stages, "peak_rss_mb": max(rss) if rss else None}


def _ratio(num: float, den: float, scale: float = 1.0):
    return round(scale * num / den, 3) if den > 0 else None


def loop_costs(rows: list[dict], slam_wall_s: float | None) -> dict:
    """Per-iteration costs and frame rates of the SLAM loop (see :data:`DEFINITIONS`).

    Args:
        rows: ``frames.csv`` rows (:func:`read_frame_rows`).
        slam_wall_s: the slam stage's wall time from the manifest, seconds.
    """
    n = len(rows)
    track_ms = sum(r["track_ms"] for r in rows)
    track_it = sum(r["track_iters"] for r in rows)
    later = rows[1:]
    map_ms = sum(r["map_ms"] for r in later)
    map_it = sum(r["map_iters"] for r in later)
    mapped = sum(1 for r in rows if r["map_iters"] > 0)
    return {
        "frames": n,
        "track_ms_per_iter": _ratio(track_ms, track_it),
        "track_iters_per_frame": _ratio(track_it, n),
        "map_ms_per_iter": _ratio(map_ms, map_it),
        "map_iters_per_mapping": _ratio(sum(r["map_iters"] for r in rows), mapped),
        "mapping_steps": mapped,
        "tracking_fps": _ratio(n, track_ms, 1000.0),
        "average_fps": _ratio(n, slam_wall_s or 0.0),
    }


def model_size(model) -> dict:
    """Parameter count and float32 size of a scene model (a ``torch.nn.Module`` such as
    :class:`spslam.field.SceneField` loaded from the saved state dict): its parameters are the
    voxel embeddings, the tri-plane features and the decoder weights; index buffers (voxel keys,
    fusion weights, plane origin, RNG state) are not counted."""
    parts = {"volume": 0, "triplane": 0, "decoders": 0}
    for name, p in model.named_parameters():
        top = name.split(".", 1)[0]
        parts[top if top in ("volume", "triplane") else "decoders"] += int(p.numel())
    n = sum(parts.values())
    return {"model_params": n, "model_mb": round(4 * n / 1e6, 3),
            **{f"model_{k}_mb": round(4 * v / 1e6, 3) for k, v in parts.items()}}
