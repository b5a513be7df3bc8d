"""``spslam-pipeline pretrain-encoder``: train the point encoder (:mod:`spslam.pretrain`) and
write the weights, their hash record and the loss curves.

Outputs for ``--out DIR/NAME.pt``:

- ``NAME.pt``: the encoder (``{"state_dict", "config"}``, :func:`spslam.encoder.save_encoder`);
- ``NAME.json``: the exact training config, seed, validation losses and the sha256 of ``NAME.pt``
  (what :func:`spslam.encoder.load_encoder` checks);
- ``NAME_loss.json``: every step's training loss and the validation curve;
- ``NAME_loss.png``: the validation (and smoothed training) loss curves.
"""

from __future__ import annotations

import json
import platform
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import torch

from pipeline.errors import InputError
from pipeline.progress import progress_bar
from pipeline.report.report import plot_curves
from spslam.config import to_dict
from spslam.encoder import save_encoder
from spslam.pretrain import PretrainConfig, pretrain


@dataclass(frozen=True)
class PretrainOutputs:
    weights: Path
    record: Path
    losses: Path
    plot: Path
    sha256: str
    seconds: float
    final_val_l1: float


def _smoothed(y: list[float], k: int = 25) -> list[float]:
    out: list[float] = []
    acc: list[float] = []
    for v in y:
        acc = (acc + [v])[-k:]
        out.append(sum(acc) / len(acc))
    return out


def _plot(path: Path, res, cfg: PretrainConfig) -> Path:
    steps = list(range(1, len(res.train_loss) + 1))
    unit = f"mean |TSDF error| / truncation ({cfg.truncation * 100:g} cm) [1]"
    return plot_curves(path, {"validation L1": (res.val_steps, res.val_l1),
                              "validation total (L1 + code norm)": (res.val_steps, res.val_total),
                              "training total (running mean of 25 steps)":
                                  (steps, _smoothed(res.train_loss))},
                       "optimiser step [1]", unit, "Point-encoder pretraining loss")


def run_pretrain(out: Path, cfg: PretrainConfig, log: Callable[[str], None] = print
                 ) -> PretrainOutputs:
    """Train with ``cfg`` and write the outputs described in the module docstring."""
    out = Path(out)
    if out.suffix != ".pt":
        raise InputError(out, "the output weights file must end in .pt")
    if out.exists() and out.is_dir():
        raise InputError(out, "is a folder, expected a .pt file path")
    with progress_bar(cfg.steps, "pretrain", "step") as bar:
        def progress(step: int, total: int, loss: float) -> None:
            bar.update(1)
            bar.set_postfix(loss=f"{loss:.4f}")
        res = pretrain(cfg, progress)
    record = {"config": to_dict(cfg), "seed": cfg.seed, "val_steps": res.val_steps,
              "val_l1": res.val_l1, "val_total": res.val_total, "final_val_l1": res.val_l1[-1],
              "train_seconds": round(res.seconds, 1), "torch": torch.__version__,
              "machine": platform.machine()}
    digest = save_encoder(out, res.encoder, record, res.decoder,
                          {"hidden": cfg.decoder_hidden, "layers": cfg.decoder_layers,
                           "point_input": cfg.point_input})
    losses = out.with_name(out.stem + "_loss.json")
    losses.write_text(json.dumps({"train_loss": res.train_loss, "val_steps": res.val_steps,
                                  "val_l1": res.val_l1, "val_total": res.val_total,
                                  "loss": "L1 on TSDF / truncation + code_reg x mean code norm"},
                                 indent=1) + "\n")
    plot = _plot(out.with_name(out.stem + "_loss.png"), res, cfg)
    log(f"pretrain-encoder: {cfg.steps} steps in {res.seconds:.0f} s, validation L1 "
        f"{res.val_l1[0]:.4f} -> {res.val_l1[-1]:.4f}; wrote {out} (sha256 {digest[:12]}...)")
    return PretrainOutputs(out, out.with_suffix(".json"), losses, plot, digest, res.seconds,
                           res.val_l1[-1])
