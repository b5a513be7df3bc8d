"""Loading the scene model a stage saved: ``weights_only`` torch load into a fresh field."""

from __future__ import annotations

from pathlib import Path

import torch

from pipeline.errors import InputError
from spslam.config import Config
from spslam.field import SceneField


def load_field(path: Path, cfg: Config) -> SceneField:
    """A fresh :class:`SceneField` with the saved model's tensors (``weights_only`` load), in
    eval mode; a damaged file or one that does not fit the config is an InputError."""
    try:
        state = torch.load(path, map_location=cfg.device, weights_only=True)
    except Exception as e:  # a damaged or foreign file: any unpickling / zip error
        raise InputError(path, f"unreadable model file ({type(e).__name__})") from None
    field = SceneField(cfg)
    try:
        field.load_state_dict(state)
    except (RuntimeError, KeyError, TypeError, ValueError, AttributeError) as e:
        msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise InputError(path, f"model does not fit the config ({msg})") from None
    return field.eval()
