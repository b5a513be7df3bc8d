"""Stage ``slam``: ``WS/ingest/scan.mcap`` -> trajectory, scene model, pixel database, per-frame
stats and an MCAP of the estimated poses.

``frames.csv`` has one row per frame: costs, the health measures and their ``flags``
(';'-separated reasons, :mod:`spslam.health`); the summary's ``health`` is the scan verdict (ok /
suspect / failed, the reason, the flagged frame ids), logged at the end of the stage.

Every ``slam.checkpoint.every`` frames the whole SLAM state is saved atomically under
``WS/checkpoints/slam/<key>/``; a rerun after a crash resumes from the newest complete checkpoint
(a damaged one is skipped with a warning). Checkpoints are keyed by the stage key, so a changed
config or input never resumes from a stale state.
"""

from __future__ import annotations

import csv
import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from pipeline.errors import InputError, StageError
from pipeline.io.checkpoints import load_latest, run_checkpointed_stage, save_checkpoint
from pipeline.io.frames import write_trajectory_mcap
from pipeline.io.loaders import setup_torch
from pipeline.io.mcap_io import ScanReader
from pipeline.io.trajectory import write_tum
from pipeline.progress import progress_bar
from pipeline.provenance import provenance, write_provenance
from pipeline.report.run_metrics import model_size
from pipeline.workspace import ARTIFACTS, Workspace
from spslam.config import Config, to_dict
from spslam.encoder import SHIPPED_WEIGHTS, EncoderWeightsError
from spslam.hashing import sha256_file
from spslam.odometry import OdometryUnavailable
from spslam.slam import SpSlam

SLAM_SECTIONS = ("seed", "device", "volume", "encoder", "triplane", "decoder", "render", "loss",
                 "tracking", "pixeldb", "mapping", "slam", "health")


@dataclass(frozen=True)
class SlamResult:
    """What the stage produced."""

    out_dir: Path
    frames: int
    skipped: bool
    summary: dict


def stage_config(cfg: Config) -> dict:
    """The parts of the config that change the slam stage's result, with the sha256 of the
    encoder weights file it names (so retrained weights rerun the stage)."""
    full = to_dict(cfg)
    out = {k: full[k] for k in SLAM_SECTIONS}
    spec = cfg.encoder.weights
    path = SHIPPED_WEIGHTS if spec == "shipped" else Path(spec)
    out["encoder_sha256"] = sha256_file(path) if spec != "random" and path.is_file() else None
    return out


def _new_slam(reader: ScanReader, cfg: Config) -> SpSlam:
    K = torch.tensor(reader.info.K, dtype=torch.float32)
    try:
        return SpSlam(cfg, K, reader.info.width, reader.info.height)
    except EncoderWeightsError as e:
        raise InputError(e.path, e.problem) from None
    except OdometryUnavailable as e:
        raise StageError(f"slam: {e}") from None


def _resume(reader: ScanReader, cfg: Config, ckpt_dir: Path, log: Callable
            ) -> tuple[SpSlam, int, list]:
    """(slam, first frame to run, timestamps so far): from the newest usable checkpoint (each
    tried on a fresh SpSlam, so a wrong-structured one leaves nothing half-loaded), else new."""
    def restore(state: dict) -> tuple[SpSlam, list]:
        slam = _new_slam(reader, cfg)
        slam.load_state_dict(state["slam"])
        return slam, list(state["timestamps"])

    resumed = load_latest(ckpt_dir, warn=log, map_location=cfg.device, restore=restore)
    if resumed is None:
        return _new_slam(reader, cfg), 0, []
    start, (slam, timestamps) = resumed
    log(f"slam: resuming from checkpoint at frame {start}")
    return slam, start, timestamps


def _run_loop(reader: ScanReader, cfg: Config, ckpt_dir: Path, log: Callable
              ) -> tuple[SpSlam, list]:
    slam, start, timestamps = _resume(reader, cfg, ckpt_dir, log)
    every = cfg.slam.checkpoint.every
    with progress_bar(len(reader), "slam", "frame") as bar:
        bar.update(start)
        for frame in reader.iter_frames(start):
            gt = None if frame.pose_gt is None else torch.from_numpy(frame.pose_gt)
            st = slam.step(torch.from_numpy(frame.rgb.copy()), torch.from_numpy(frame.depth.copy()),
                           gt)
            if st.no_depth:
                _no_depth(reader, slam, frame.index, log)
            timestamps.append(frame.timestamp)
            bar.update(1)
            done = frame.index + 1
            if done % every == 0 and done < len(reader):
                with slam.timers.section("checkpoint_io"):
                    save_checkpoint(ckpt_dir, done, {"slam": slam.state_dict(),
                                                     "timestamps": timestamps},
                                    keep=cfg.slam.checkpoint.keep)
    return slam, timestamps


def _no_depth(reader: ScanReader, slam: SpSlam, index: int, log: Callable) -> None:
    """Warn that frame ``index`` was skipped for want of depth; StageError when it is the first
    frame (the map cannot start) or when more than half of the scan's frames are skipped."""
    log(f"warning: {reader.path}: frame {index} has no valid depth "
        f"(under slam.min_depth_fraction {slam.cfg.slam.min_depth_fraction:g} of its pixels); "
        "tracking and mapping skip it")
    n, total = len(slam.skipped), len(reader)
    if index == 0:
        raise StageError(f"{reader.path}: frame 0 has no valid depth, so the map cannot start")
    if 2 * n > total:
        raise StageError(f"{reader.path}: {n} of {total} frames have no valid depth; at least "
                         "half must have")


def _write_outputs(tmp: Path, slam: SpSlam, timestamps: list, gt: dict) -> dict:
    names = ARTIFACTS["slam"]
    poses = slam.poses_matrix().cpu().numpy().astype(np.float64)
    write_tum(tmp / names["trajectory"], timestamps, poses)
    torch.save(slam.field.state_dict(), tmp / names["model"])
    torch.save(slam.pixeldb.state_dict(), tmp / names["pixeldb"])
    rows = [dataclasses.asdict(s) for s in slam.stats]
    with open(tmp / names["stats"], "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]) + ["timestamp"])
        w.writeheader()
        for r, t in zip(rows, timestamps, strict=True):
            w.writerow({**r, "timestamp": f"{t:.6f}"})
    write_trajectory_mcap(tmp / names["poses_mcap"], "slam", timestamps, poses, gt)
    return _summary(slam)


def _summary(slam: SpSlam) -> dict:
    st = slam.stats
    track = [s.track_ms / s.track_iters for s in st if s.track_iters]
    mapping = [s.map_ms / s.map_iters for s in st if s.map_iters and s.frame > 0]
    return {
        "frames": len(st),
        "frames_no_depth": len(slam.skipped),
        "frames_recovered": len(slam.recovered),
        "voxels": slam.field.volume.num_voxels,
        **model_size(slam.field),
        "pixeldb_mb": round(slam.pixeldb.nbytes / 1e6, 3),
        "track_ms_per_iter": round(float(np.mean(track)), 2) if track else None,
        "map_ms_per_iter": round(float(np.mean(mapping)), 2) if mapping else None,
        "frame_ms_per_hundred": _per_hundred([s.frame_ms for s in st]),
        "steady_fps": _steady_fps([s.frame_ms for s in st]),
        "profile_ms_per_frame": {k: v["ms_per_frame"]
                                 for k, v in slam.timers.summary(len(st)).items()},
        "health": slam.verdict().as_dict(),
    }


def _steady_fps(ms: list[float], warmup: int = 10) -> float | None:
    """Frames per second of the loop's steps after the first ``warmup`` frames (frame 0's long
    first mapping and frame 1's longer tracking left out; reading frames and checkpoints are not
    in a step: the stage's wall-clock rate is eval's average_fps)."""
    later = ms[warmup:]
    return round(1e3 * len(later) / sum(later), 3) if later and sum(later) > 0 else None


def _per_hundred(ms: list[float]) -> list[float]:
    """Mean wall ms per frame over each block of 100 frames (the last block may be shorter):
    whether the cost per frame stays flat over a long scan."""
    return [round(float(np.mean(ms[i:i + 100])), 1) for i in range(0, len(ms), 100)]


def _ids_text(ids: list[int], most: int = 20) -> str:
    """'3, 4, 9' (the first ``most`` ids, then '... (N in all)')."""
    text = ", ".join(str(i) for i in ids[:most])
    return text + (f", ... ({len(ids)} in all)" if len(ids) > most else "")


def run(ws: Workspace, cfg: Config, force: bool = False,
        log: Callable[[str], None] = print) -> SlamResult:
    """Run the SLAM pass on the workspace's ingested scan."""
    rec = ws.require_done("ingest")
    scan = ws.artifact("ingest", "scan")
    inputs = {"scan": rec["outputs"][ARTIFACTS["ingest"]["scan"]]}
    scfg = stage_config(cfg)

    def body(tmp: Path, key: str) -> dict:
        setup_torch(cfg)
        if torch.device(cfg.device).type == "cuda":
            torch.cuda.reset_peak_memory_stats(torch.device(cfg.device))
        reader = ScanReader(scan)
        ckpt_dir = ws.checkpoint_dir("slam", key)
        t0 = time.perf_counter()
        slam, timestamps = _run_loop(reader, cfg, ckpt_dir, log)
        wall = time.perf_counter() - t0
        summary = _write_outputs(tmp, slam, timestamps, reader.gt_poses())
        summary["loop_s"] = round(wall, 2)
        if slam.device.type == "cuda":  # peak of this stage's allocations on the device, MiB
            summary["peak_gpu_mb"] = round(torch.cuda.max_memory_allocated(slam.device) / 2**20,
                                           1)
        write_provenance(tmp / ARTIFACTS["slam"]["provenance"],
                         provenance("slam", scfg, inputs, key, {"summary": summary}))
        return summary

    outcome = run_checkpointed_stage(ws, "slam", scfg, inputs, body, force=force, log=log)
    summary = outcome.record.get("result", {})
    if not outcome.skipped:
        log(f"slam: {summary.get('frames')} frames ({summary.get('frames_no_depth')} without "
            f"depth, skipped), {summary.get('voxels')} voxels, "
            f"model {summary.get('model_mb')} MB (parameters, float32), "
            f"tracking {summary.get('track_ms_per_iter')} ms/it, "
            f"mapping {summary.get('map_ms_per_iter')} ms/it")
    health = summary.get("health")
    if health:
        log(f"slam: verdict {health['verdict']}: {health['reason']}"
            + (f"; frames {_ids_text(health['flagged_frames'])}" if health["flagged_frames"]
               else ""))
    return SlamResult(outcome.out_dir, summary.get("frames", 0), outcome.skipped, summary)
