"""The stage chain: ingest -> slam -> refine -> mesh -> texture -> eval in one workspace.

Each stage skips itself when its record is current (workspace manifest), so running the chain
again does only what is missing or stale, and resumes a stage that was interrupted.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from pipeline.errors import PipelineError
from pipeline.progress import stage_logger
from pipeline.workspace import STAGES, Workspace


def _ingest(ws, cfg, src, force, log, **_):
    from pipeline.stages import ingest
    if src is None:
        raise PipelineError("the chain starts at ingest but no source recording was given")
    ingest.run(ws, cfg, src, force=force, log=log)


def _slam(ws, cfg, src, force, log, **_):
    from pipeline.stages import slam
    slam.run(ws, cfg, force=force, log=log)


def _refine(ws, cfg, src, force, log, **_):
    from pipeline.stages import refine
    refine.run(ws, cfg, force=force, log=log)


def _mesh(ws, cfg, src, force, log, **_):
    from pipeline.stages import mesh
    mesh.run(ws, cfg, force=force, log=log)


def _texture(ws, cfg, src, force, log, **_):
    from pipeline.stages import texture
    texture.run(ws, cfg, force=force, log=log)


def _eval(ws, cfg, src, force, log, gt_traj=None, gt_mesh=None, **_):
    from pipeline.stages import evaluate
    evaluate.run(ws, cfg, gt_traj=gt_traj, gt_mesh=gt_mesh, force=force, log=log)


# Stage name -> callable(ws, cfg, src, force, log, **extra); extra holds the eval stage's
# ground-truth options (gt_traj, gt_mesh), ignored by the other stages. Every stage of STAGES is
# listed; run_chain skips a name without a runner with a note (ChainResult.not_built), which a
# stage added to STAGES before its module would meet.
STAGE_RUNNERS: dict[str, Callable] = {
    "ingest": _ingest,
    "slam": _slam,
    "refine": _refine,
    "mesh": _mesh,
    "texture": _texture,
    "eval": _eval,
}


@dataclass(frozen=True)
class ChainResult:
    ran: tuple[str, ...]          # stages called (each may have skipped itself as current)
    not_built: tuple[str, ...]    # stages in the range that this version does not have


def stage_range(start: str | None, stop: str | None) -> tuple[str, ...]:
    """The stages from ``start`` to ``stop`` inclusive, in chain order."""
    for name in (start, stop):
        if name is not None and name not in STAGES:
            raise PipelineError(f"unknown stage {name!r} (stages: {', '.join(STAGES)})")
    i = STAGES.index(start) if start else 0
    j = STAGES.index(stop) if stop else len(STAGES) - 1
    if i > j:
        raise PipelineError(f"--from {start} comes after --to {stop}")
    return STAGES[i:j + 1]


def run_chain(ws: Workspace, cfg, src: Path | None = None, start: str | None = None,
              stop: str | None = None, force: bool = False,
              echo: Callable[[str], None] = print, gt_traj: Path | None = None,
              gt_mesh: Path | None = None) -> ChainResult:
    """Run the stages from ``start`` to ``stop`` on ``ws`` with config ``cfg``; ``gt_traj`` /
    ``gt_mesh`` go to the eval stage (default: the ground truth the scan carries)."""
    ran, missing = [], []
    for name in stage_range(start, stop):
        runner = STAGE_RUNNERS.get(name)
        if runner is None:
            missing.append(name)
            echo(f"run: {name} is not built in this version; skipped")
            continue
        echo(f"run: {name}")
        runner(ws, cfg, src, force, stage_logger(ws.log_path(name)), gt_traj=gt_traj,
               gt_mesh=gt_mesh)
        ran.append(name)
    return ChainResult(tuple(ran), tuple(missing))
