"""Stage ``refine``: the slam stage's model, trajectory and pixel database -> a refined trajectory
and model, jointly optimised over all frames (:class:`spslam.refine.Refinement`).

Outputs (``WS/refine/``):

- ``trajectory.txt``: the refined poses (TUM, camera-to-world, OpenCV camera frame);
- ``model.pt``: the refined scene field's state dict;
- ``poses.mcap``: the refined poses for Foxglove (:func:`pipeline.io.frames.write_trajectory_mcap`,
  topic ``/refine/pose``), the final trajectory to open beside the scan;
- ``losses.json``: the training loss of every iteration and each frame's loss on a fixed pixel
  sample before and after; ``losses.png`` plots them;
- ``provenance.json``.

With ``refine.iters`` 0 the slam stage's trajectory and model are copied unchanged. Every
``refine.checkpoint.every`` iterations the whole state is saved atomically under
``WS/checkpoints/refine/<key>/``; a rerun after a crash resumes from the newest complete one and,
on the CPU with deterministic settings, gives the same numbers as an uninterrupted run.
"""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from pipeline.errors import StageError
from pipeline.io.checkpoints import load_latest, run_checkpointed_stage, save_checkpoint
from pipeline.io.frames import write_trajectory_mcap
from pipeline.io.loaders import load_field, load_pixeldb, setup_torch
from pipeline.io.mcap_io import ScanReader
from pipeline.io.trajectory import read_tum, write_tum
from pipeline.progress import progress_bar
from pipeline.provenance import config_sections, write_stage_provenance
from pipeline.report.report import plot_refine_losses
from pipeline.workspace import ARTIFACTS, Workspace
from spslam.config import Config
from spslam.geometry import matrix_to_pose7, pose7_to_matrix
from spslam.refine import Refinement, frame_losses

REFINE_SECTIONS = ("seed", "device", "volume", "triplane", "decoder", "render", "loss", "pixeldb",
                   "refine")


@dataclass(frozen=True)
class RefineResult:
    """What the stage produced."""

    out_dir: Path
    iterations: int
    skipped: bool
    summary: dict


def stage_config(cfg: Config) -> dict:
    """The parts of the config that change the refine stage's result (with the torch settings
    of ``slam``: deterministic algorithms and threads)."""
    torch_cfg = {"deterministic": cfg.slam.deterministic, "threads": cfg.slam.threads}
    return {**config_sections(cfg, REFINE_SECTIONS), "torch": torch_cfg}


def _refine(refiner: Refinement, cfg: Config, ckpt_dir: Path, log: Callable) -> list[float]:
    rc = cfg.refine
    with progress_bar(rc.iters, "refine", "it") as bar:
        bar.update(refiner.iteration)

        def after(i: int) -> None:
            bar.update(1)
            if i % rc.checkpoint.every == 0 and i < rc.iters:
                save_checkpoint(ckpt_dir, i, {"refine": refiner.state_dict()},
                                keep=rc.checkpoint.keep)
            if i % max(rc.iters // 10, 1) == 0:
                log(f"refine: iteration {i}/{rc.iters}, loss {refiner.losses[-1]:.5f}")

        return refiner.run(after)


def _optimise(tmp: Path, ws: Workspace, cfg: Config, ckpt_dir: Path, log: Callable) -> dict:
    """Load the slam outputs, refine (resuming from a checkpoint), write the refined outputs."""
    names = ARTIFACTS["refine"]
    model_path, traj_path = ws.artifact("slam", "model"), ws.artifact("slam", "trajectory")
    field = load_field(model_path, cfg)
    db = load_pixeldb(ws.artifact("slam", "pixeldb"), cfg)
    stamps, T = read_tum(traj_path)
    scan = ScanReader(ws.artifact("ingest", "scan"))
    K = torch.tensor(scan.info.K, dtype=torch.float32)
    poses = matrix_to_pose7(torch.from_numpy(T)).float().to(cfg.device)
    try:
        before = frame_losses(field, poses, db, K, cfg, cfg.refine.eval_pixels)
        resumed = load_latest(ckpt_dir, warn=log, map_location=cfg.device,
                              restore=_refine_state)
        state = None if resumed is None else resumed[1]
        refiner = Refinement(field, poses, db, K, cfg, state)
    except ValueError as e:  # poses and pixel database of different runs
        raise StageError(f"{traj_path}: does not match {ws.artifact('slam', 'pixeldb')} ({e})"
                         ) from None
    if state is not None:
        log(f"refine: resuming from checkpoint at iteration {refiner.iteration}")
    t0 = time.perf_counter()
    losses = _refine(refiner, cfg, ckpt_dir, log)
    loop_s = time.perf_counter() - t0
    refined = refiner.refined_poses()
    after = frame_losses(field, refined, db, K, cfg, cfg.refine.eval_pixels)
    final = pose7_to_matrix(refined.detach().cpu().double()).numpy()
    if cfg.refine.iters == 0:  # pass the slam outputs through, byte for byte
        shutil.copyfile(traj_path, tmp / names["trajectory"])
        shutil.copyfile(model_path, tmp / names["model"])
        final = T
    else:
        write_tum(tmp / names["trajectory"], stamps, final)
        torch.save(field.state_dict(), tmp / names["model"])
    write_trajectory_mcap(tmp / names["poses_mcap"], "refine", stamps, final, scan.gt_poses())
    return _write_losses(tmp, losses, before.numpy(), after.numpy(), loop_s)


def _write_losses(tmp: Path, losses: list, before: np.ndarray, after: np.ndarray,
                  loop_s: float) -> dict:
    """losses.json and losses.png (deterministic: no timings); returns the summary with the
    timings, for the manifest and the provenance."""
    names = ARTIFACTS["refine"]
    summary = {"iterations": len(losses), "frames": int(before.size),
               "loss_before": float(np.nanmean(before)), "loss_after": float(np.nanmean(after))}
    data = {"unit": "weighted training loss (unitless)", "summary": summary,
            "iteration_losses": losses,
            "per_frame": {"before": _finite(before), "after": _finite(after)}}
    (tmp / names["losses"]).write_text(json.dumps(data, indent=1) + "\n")
    plot_refine_losses(tmp / names["plot_losses"], losses, before, after)
    ms = round(1e3 * loop_s / len(losses), 2) if losses else None
    return {**summary, "loop_s": round(loop_s, 2), "ms_per_iter": ms}


def _finite(values: np.ndarray) -> list:
    return [float(v) if np.isfinite(v) else None for v in values]


def _refine_state(state: dict) -> dict:
    """The refinement state of a checkpoint; KeyError or TypeError when it has none."""
    if not isinstance(state["refine"], dict):
        raise TypeError("'refine' is not a state dict")
    return state["refine"]


def run(ws: Workspace, cfg: Config, force: bool = False,
        log: Callable[[str], None] = print) -> RefineResult:
    """Refine the slam stage's poses and model jointly over all frames."""
    slam = ws.require_done("slam")["outputs"]
    ingest = ws.require_done("ingest")["outputs"]
    sn = ARTIFACTS["slam"]
    inputs = {"model": slam[sn["model"]], "trajectory": slam[sn["trajectory"]],
              "pixeldb": slam[sn["pixeldb"]], "scan": ingest[ARTIFACTS["ingest"]["scan"]]}
    scfg = stage_config(cfg)

    def body(tmp: Path, key: str) -> dict:
        setup_torch(cfg)
        device = torch.device(cfg.device)
        if device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(device)
        summary = _optimise(tmp, ws, cfg, ws.checkpoint_dir("refine", key), log)
        if device.type == "cuda":  # peak of this stage's allocations on the device, MiB
            summary["peak_gpu_mb"] = round(torch.cuda.max_memory_allocated(device) / 2**20, 1)
        write_stage_provenance(tmp, "refine", scfg, inputs, key, {"summary": summary})
        log(f"refine: {summary['iterations']} iterations over {summary['frames']} frames, "
            f"loss {summary['loss_before']:.5f} -> {summary['loss_after']:.5f}, "
            f"{summary['ms_per_iter']} ms/it")
        return summary

    outcome = run_checkpointed_stage(ws, "refine", scfg, inputs, body, force=force, log=log)
    summary = outcome.record.get("result", {})
    return RefineResult(outcome.out_dir, summary.get("iterations", 0), outcome.skipped, summary)
