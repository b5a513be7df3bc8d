"""The point encoder (scene priors) and the pooling of its codes to voxel corners.

BNV-Fusion style: each point contributes to the 8 corners of its enclosing voxel (grid conventions
in :mod:`spslam.volume`). For each (point, corner) pair the encoder sees 6 numbers: the offset
from the point to the corner in voxel units (``corner - point / voxel_size``, each in (-1, 1]) and
the point's world normal. Its outputs are mean-pooled per corner; a corner's frame weight is
``min(n / full_weight_points, 1)`` with n the points pooled there.

The pretrained weights will ship as ``spslam/weights/point_encoder.pt`` (a state dict of
:class:`PointEncoder`, optionally wrapped as ``{"state_dict": ..., "config": ...}``). Until then
``load_encoder("shipped", seed)`` warns and returns a seeded random encoder.
"""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import torch
from torch import Tensor, nn

from .volume import CORNER_OFFSETS, pack_coords, point_voxels

__all__ = ["PointEncoder", "encode_frame", "load_encoder", "seeded_init_", "SHIPPED_WEIGHTS"]

SHIPPED_WEIGHTS = Path(__file__).parent / "weights" / "point_encoder.pt"
"""Where the pretrained point-encoder weights are shipped."""

_CHUNK = 1 << 11  # points per encoder pass (x 8 corners): cache-sized activations, 3x faster


def seeded_init_(module: nn.Module, seed: int) -> nn.Module:
    """Re-initialise every ``nn.Linear`` in ``module`` like PyTorch's default
    (U(-1/sqrt(fan_in), 1/sqrt(fan_in)) for weights and biases), from a CPU generator seeded with
    ``seed``: the same numbers on every device. Returns ``module``."""
    gen = torch.Generator().manual_seed(int(seed))
    for layer in module.modules():
        if isinstance(layer, nn.Linear):
            bound = 1.0 / math.sqrt(layer.in_features)
            with torch.no_grad():
                for p in (layer.weight, layer.bias):
                    if p is not None:
                        w = torch.empty(p.shape, dtype=torch.float64).uniform_(-bound, bound,
                                                                               generator=gen)
                        p.copy_(w.to(p))
    return module


class PointEncoder(nn.Module):
    """3 FC layers with ReLU: 6 -> hidden -> hidden -> hidden -> embed_dim (no output activation).

    Input (..., 6): offset to the corner in voxel units (3), world normal (3). Output (..., D).
    """

    def __init__(self, hidden: int = 64, embed_dim: int = 8):
        super().__init__()
        self.hidden, self.embed_dim = hidden, embed_dim
        self.net = nn.Sequential(
            nn.Linear(6, hidden), nn.ReLU(inplace=True),
            nn.Linear(hidden, hidden), nn.ReLU(inplace=True),
            nn.Linear(hidden, hidden), nn.ReLU(inplace=True),
            nn.Linear(hidden, embed_dim))

    def forward(self, x: Tensor) -> Tensor:
        if x.shape[-1] != 6:
            raise ValueError(f"encoder input must have shape (..., 6), got {tuple(x.shape)}")
        return self.net(x)


def encode_frame(points: Tensor, normals: Tensor, voxel_size: float, encoder: PointEncoder,
                 full_weight_points: int = 32) -> tuple[Tensor, Tensor, Tensor]:
    """Encode one frame's points into codes at the corners of their voxels.

    Args:
        points: (N, 3) world points; normals: (N, 3) world unit normals.
        voxel_size: voxel edge in metres.
        encoder: the point encoder (its device and dtype are used).
        full_weight_points: n at which a corner's frame weight reaches 1.
    Returns:
        corner_keys (K,) sorted unique int64 keys, codes (K, D) mean-pooled encoder outputs,
        weights (K,) = min(n / full_weight_points, 1). Differentiable w.r.t. the encoder.
        Non-finite points are dropped; N = 0 gives K = 0.
    """
    if points.ndim != 2 or points.shape[-1] != 3 or normals.shape != points.shape:
        raise ValueError(f"points and normals must both have shape (N, 3), got "
                         f"{tuple(points.shape)} and {tuple(normals.shape)}")
    ref = next(encoder.parameters())
    points, normals = points.to(ref), normals.to(ref)
    base, frac, finite = point_voxels(points, voxel_size)
    keep = finite & torch.isfinite(normals).all(-1)
    base, frac, normals = base[keep], frac[keep], normals[keep]
    offsets = CORNER_OFFSETS.to(base.device)
    keys = pack_coords(base[:, None, :] + offsets).reshape(-1)  # (N*8,)
    uniq, inverse, counts = torch.unique(keys, return_inverse=True, return_counts=True)
    off = offsets.to(frac.dtype)
    sums = ref.new_zeros(uniq.numel(), encoder.embed_dim)
    for start in range(0, frac.shape[0], _CHUNK):
        f, n = frac[start:start + _CHUNK], normals[start:start + _CHUNK]
        x = torch.cat([off[None] - f[:, None, :], n[:, None, :].expand(-1, 8, -1)], dim=-1)
        sums = sums.index_add(0, inverse[8 * start:8 * (start + f.shape[0])],
                              encoder(x.reshape(-1, 6)))
    cnt = counts.to(ref.dtype)
    codes = sums / cnt.clamp_min(1)[:, None]
    weights = (cnt / float(full_weight_points)).clamp_max(1.0)
    return uniq, codes, weights


def load_encoder(spec: str, seed: int, device: torch.device | str = "cpu", hidden: int = 64,
                 embed_dim: int = 8) -> PointEncoder:
    """Build the point encoder.

    Args:
        spec: 'random' (seeded random init, the ablation), 'shipped' (the package's pretrained
            weights at :data:`SHIPPED_WEIGHTS`; a seeded random encoder with a warning while none
            ship), or a path to a state-dict file (loaded with ``weights_only=True``).
        seed: seed of the random init.
    Returns:
        the encoder in eval mode on ``device``.
    """
    enc = seeded_init_(PointEncoder(hidden, embed_dim), seed)
    if spec == "random":
        pass
    elif spec == "shipped" and not SHIPPED_WEIGHTS.exists():
        warnings.warn("no pretrained point-encoder weights ship with this package yet "
                      f"({SHIPPED_WEIGHTS} is missing): using a seeded random encoder, so the "
                      "scene priors are NOT pretrained", RuntimeWarning, stacklevel=2)
    else:
        path = SHIPPED_WEIGHTS if spec == "shipped" else Path(spec)
        if not path.is_file():
            raise FileNotFoundError(f"point-encoder weights not found: {path}")
        state = torch.load(path, map_location="cpu", weights_only=True)
        if isinstance(state, dict) and "state_dict" in state:
            state = state["state_dict"]
        enc.load_state_dict(state)
    return enc.to(device).eval()
