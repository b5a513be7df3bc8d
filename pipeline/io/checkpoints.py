"""In-stage checkpoints of long stages: atomic, hash-checked, loaded with ``weights_only=True``.

A checkpoint ``ckpt-<step>.pt`` is written to a temp name and renamed into place, then its sha256
is written beside it (``.sha256``); a checkpoint without a matching hash is incomplete or corrupt.
:func:`load_latest` takes the newest complete one and skips a damaged one with a warning, in favour
of the previous — it never loads half a checkpoint. Checkpoints hold tensors and plain data only.
"""

from __future__ import annotations

import os
import re
import shutil
from pathlib import Path
from typing import Any, Callable

import torch

from pipeline.workspace import StageOutcome, Workspace
from spslam.hashing import sha256_file

_NAME = re.compile(r"^ckpt-(\d{8})\.pt$")


def _path(folder: Path, step: int) -> Path:
    return folder / f"ckpt-{step:08d}.pt"


def save_checkpoint(folder: Path, step: int, state: dict, keep: int = 2) -> Path:
    """Write ``state`` as checkpoint ``step`` atomically; keep the newest ``keep`` ones."""
    folder.mkdir(parents=True, exist_ok=True)
    final = _path(folder, step)
    tmp = final.with_name(f".{final.name}.tmp-{os.getpid()}")
    torch.save(state, tmp)
    with open(tmp, "rb+") as f:
        os.fsync(f.fileno())
    os.replace(tmp, final)
    digest = sha256_file(final)
    side_tmp = final.with_name(f".{final.name}.sha256.tmp")
    side_tmp.write_text(digest + "\n")
    os.replace(side_tmp, final.with_name(final.name + ".sha256"))
    for old in list_checkpoints(folder)[:-keep] if keep > 0 else []:
        old.unlink(missing_ok=True)
        old.with_name(old.name + ".sha256").unlink(missing_ok=True)
    return final


def list_checkpoints(folder: Path) -> list[Path]:
    """Checkpoint files in ascending step order (complete or not)."""
    if not folder.is_dir():
        return []
    return sorted(p for p in folder.iterdir() if _NAME.match(p.name))


def step_of(path: Path) -> int:
    m = _NAME.match(path.name)
    if m is None:
        raise ValueError(f"{path}: not a checkpoint file name")
    return int(m.group(1))


STRUCTURE_ERRORS = (KeyError, TypeError, ValueError, IndexError, AttributeError, RuntimeError)
"""What ``restore`` raises on a checkpoint of the wrong structure (keys, types or shapes)."""


def load_latest(folder: Path, warn: Callable[[str], None] = print,
                map_location: str | torch.device = "cpu",
                restore: Callable[[dict], Any] = lambda state: state) -> tuple[int, Any] | None:
    """The newest complete checkpoint as ``(step, restore(state))``, or None when there is none.

    ``restore`` builds what the stage resumes from; when it raises one of
    :data:`STRUCTURE_ERRORS` the checkpoint is skipped with a warning, like a corrupt one."""
    for path in reversed(list_checkpoints(folder)):
        side = path.with_name(path.name + ".sha256")
        try:
            expected = side.read_text().strip()
        except OSError:
            warn(f"warning: {path}: checkpoint has no hash (incomplete), skipped")
            continue
        if sha256_file(path) != expected:
            warn(f"warning: {path}: checkpoint is corrupt (hash mismatch), skipped")
            continue
        try:
            state: Any = torch.load(path, map_location=map_location, weights_only=True)
        except Exception as e:  # a damaged file must never stop the resume
            warn(f"warning: {path}: checkpoint cannot be loaded ({type(e).__name__}), skipped")
            continue
        try:
            return step_of(path), restore(state)
        except STRUCTURE_ERRORS as e:
            warn(f"warning: {path}: checkpoint has the wrong structure ({type(e).__name__}: "
                 f"{e}), skipped")
    return None


def run_checkpointed_stage(ws: Workspace, stage: str, config: Any, inputs: dict,
                           body: Callable[[Path, str], dict | None], force: bool = False,
                           log: Callable[[str], None] = print) -> StageOutcome:
    """:meth:`Workspace.run_stage` of a stage that checkpoints under
    ``ws.checkpoint_dir(stage, key)``; its checkpoints are removed once it is done."""
    outcome = ws.run_stage(stage, config, inputs, body, force=force, log=log)
    if not outcome.skipped:
        shutil.rmtree(ws.checkpoint_dir(stage, outcome.key), ignore_errors=True)
    return outcome
