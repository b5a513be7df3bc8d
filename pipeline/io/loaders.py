"""Loading what a stage saved (``weights_only`` torch loads: the scene model into a fresh field,
the pixel database; meshes), the torch set-up of the optimising stages, and which stage's model and
trajectory the later stages use."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import trimesh

from pipeline.errors import InputError, StageError
from pipeline.workspace import Workspace
from spslam.config import Config
from spslam.field import SceneField
from spslam.pixeldb import PixelDB

_FIT_ERRORS = (RuntimeError, KeyError, TypeError, ValueError, AttributeError, IndexError)


def _load_tensors(path: Path, cfg: Config, what: str):
    try:
        return torch.load(path, map_location=cfg.device, weights_only=True)
    except Exception as e:  # a damaged or foreign file: any unpickling / zip error
        raise InputError(path, f"unreadable {what} file ({type(e).__name__})") from None


def _first_line(e: Exception) -> str:
    return str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__


def _misfit(path: Path, what: str, e: Exception) -> InputError:
    return InputError(path, f"{what} does not fit the config ({_first_line(e)})")


def load_field(path: Path, cfg: Config) -> SceneField:
    """A fresh :class:`SceneField` with the saved model's tensors (``weights_only`` load), in
    eval mode; a damaged file or one that does not fit the config is an InputError."""
    state = _load_tensors(path, cfg, "model")
    field = SceneField(cfg)
    try:
        field.load_state_dict(state)
    except _FIT_ERRORS as e:
        raise _misfit(path, "model", e) from None
    return field.eval()


def load_pixeldb(path: Path, cfg: Config) -> PixelDB:
    """The slam stage's pixel database (``weights_only`` load); a damaged file or one that does
    not fit ``cfg.pixeldb`` is an InputError."""
    state = _load_tensors(path, cfg, "pixel database")
    db = PixelDB(cfg.pixeldb.per_frame, cfg.device, min_depth=cfg.volume.min_depth,
                 max_depth=cfg.volume.max_depth)
    try:
        db.load_state_dict(state)
    except _FIT_ERRORS as e:
        raise _misfit(path, "pixel database", e) from None
    return db


def read_mesh(path: Path) -> trimesh.Trimesh:
    """A triangle mesh (metres) from a PLY/OBJ/... file; InputError without faces or area."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "no such mesh file")
    try:
        mesh = trimesh.load(path, force="mesh", process=False)
    except Exception as e:  # trimesh raises many types on malformed files
        raise InputError(path, f"unreadable mesh ({type(e).__name__}: {_first_line(e)})"
                         ) from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise InputError(path, "mesh has no faces")
    if not np.all(np.isfinite(mesh.vertices)) or not mesh.area > 0:
        raise InputError(path, "mesh has non-finite vertices or no surface area")
    return mesh


def setup_torch(cfg: Config) -> None:
    """Device check, thread count and deterministic algorithms (``cfg.slam``) of a stage that
    optimises: on the CPU, the same inputs give the same numbers."""
    if cfg.device.startswith("cuda") and not torch.cuda.is_available():
        raise StageError(f"device '{cfg.device}' requested but CUDA is not available")
    if cfg.slam.threads > 0:
        torch.set_num_threads(cfg.slam.threads)
    torch.use_deterministic_algorithms(cfg.slam.deterministic, warn_only=True)


def estimate_source(ws: Workspace) -> str:
    """The stage whose scene model and trajectory later stages use: ``refine`` when it is done,
    else ``slam`` (which must be done)."""
    rec = ws.record("refine")
    if rec is not None and rec.get("status") == "done":
        return "refine"
    ws.require_done("slam")
    return "slam"
