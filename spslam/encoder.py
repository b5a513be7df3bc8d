"""The point encoder (scene priors) and the pooling of its codes to voxel corners.

BNV-Fusion style: each point contributes to the 8 corners of its enclosing voxel (grid conventions
in :mod:`spslam.volume`). For each (point, corner) pair the encoder sees 6 numbers: the offset
from the point to the corner in voxel units (``corner - point / voxel_size``, each in (-1, 1]) and
the point's world normal. Its outputs are mean-pooled per corner; a corner's frame weight is
``min(n / full_weight_points, 1)`` with n the points pooled there.

The pretrained weights ship as ``spslam/weights/point_encoder.pt`` (``{"state_dict": ...,
"config": ...}``, written by :func:`save_encoder`) with a sidecar ``point_encoder.json`` that
records the training config, seed, validation losses and the file's sha256. :func:`load_encoder`
checks that hash (when a sidecar exists; the shipped weights must have one) and the layer shapes,
and raises :class:`EncoderWeightsError` on a mismatch. ``spslam.pretrain`` trains them.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
from pathlib import Path
from typing import Any, TypeVar

import torch
from torch import Tensor, nn

from .geometry import depth_to_camera_points, points_with_normals, pose_to_rt
from .hashing import sha256_file
from .volume import CORNER_OFFSETS, pack_coords, point_voxels

__all__ = ["PointEncoder", "EncoderWeightsError", "frame_points", "corner_pairs", "encode_frame",
           "load_encoder", "save_encoder", "sidecar", "seeded_init_",
           "SHIPPED_WEIGHTS", "load_prior_decoder"]

SHIPPED_WEIGHTS = Path(__file__).parent / "weights" / "point_encoder.pt"
"""Where the pretrained point-encoder weights are shipped."""

_CHUNK = 1 << 11  # points per encoder pass (x 8 corners): cache-sized activations, 3x faster


M = TypeVar("M", bound=nn.Module)


def seeded_init_(module: M, seed: int) -> M:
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


class EncoderWeightsError(ValueError):
    """A point-encoder weights file is missing, damaged, fails its hash or does not fit the
    architecture. ``str(e)`` is one line naming the file and the problem."""

    def __init__(self, path: str | Path, problem: str):
        self.path, self.problem = str(path), problem
        super().__init__(f"{self.path}: {problem}")


def frame_points(depth: Tensor, K: Tensor, T: Tensor, min_depth: float, max_depth: float,
                 normal_radius_px: int, pixel_stride: int = 1) -> tuple[Tensor, Tensor]:
    """The world points and normals of a depth frame that the encoder sees.

    Back-projects the valid pixels (``min_depth < D <= max_depth``), estimates camera-frame
    normals by finite differences (:func:`spslam.geometry.normals_from_depth`, radius
    ``normal_radius_px``), keeps every ``pixel_stride``-th pixel per axis with a valid normal and
    moves both to the world frame.

    Args:
        depth: (H, W) metres; K: (3, 3); T: camera-to-world (4, 4) or (7,).
    Returns:
        points (N, 3), normals (N, 3) unit, world frame, float32.
    """
    dev = depth.device
    depth = depth.to(torch.float32)
    s = max(int(pixel_stride), 1)
    if normal_radius_px % s == 0:  # the differences' neighbours are strided pixels themselves
        pts, valid = depth_to_camera_points(depth, K.to(dev), min_depth, max_depth, stride=s)
        pts, nrm = points_with_normals(pts, normal_radius_px // s, valid)
    else:
        pts, valid = depth_to_camera_points(depth, K.to(dev), min_depth, max_depth)
        pts, nrm = points_with_normals(pts, normal_radius_px, valid, stride=s)
    R, t = pose_to_rt(T.to(dev, torch.float32))
    return pts @ R.transpose(0, 1) + t, nrm @ R.transpose(0, 1)


def corner_pairs(points: Tensor, normals: Tensor, voxel_size: float
                 ) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """The (point, corner) pairs of a frame, before encoding.

    Args:
        points: (N, 3) world points; normals: (N, 3) world normals (same dtype).
    Returns:
        corner_keys (K,) sorted unique int64, inverse (N'*8,) the corner row of each pair (point
        p's 8 pairs at ``8p .. 8p+7``, corners in :data:`CORNER_OFFSETS` order), counts (K,)
        pairs per corner, frac (N', 3) positions inside the voxels, normals (N', 3); N' keeps the
        finite points.
    """
    if points.ndim != 2 or points.shape[-1] != 3 or normals.shape != points.shape:
        raise ValueError(f"points and normals must both have shape (N, 3), got "
                         f"{tuple(points.shape)} and {tuple(normals.shape)}")
    base, frac, finite = point_voxels(points, voxel_size)
    keep = finite & torch.isfinite(normals).all(-1)
    base, frac, normals = base[keep], frac[keep], normals[keep]
    keys = pack_coords(base[:, None, :] + CORNER_OFFSETS.to(base.device)).reshape(-1)
    uniq, inverse, counts = torch.unique(keys, return_inverse=True, return_counts=True)
    return uniq, inverse, counts, frac, normals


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
    ref = next(encoder.parameters())
    uniq, inverse, counts, frac, normals = corner_pairs(points.to(ref), normals.to(ref),
                                                        voxel_size)
    off = CORNER_OFFSETS.to(frac.device, frac.dtype)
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


# ----------------------------------------------------------------------------- weights files
def sidecar(path: str | Path) -> Path:
    """The JSON record beside a weights file: ``point_encoder.pt`` -> ``point_encoder.json``."""
    return Path(path).with_suffix(".json")


def save_encoder(path: str | Path, encoder: PointEncoder, record: dict,
                 decoder: nn.Module | None = None, decoder_arch: dict | None = None) -> str:
    """Write ``{"state_dict", "config"}`` (plus ``"decoder"``, the pretrained geometry decoder's
    state, when given, its architecture ``decoder_arch`` under ``config["decoder"]``) to ``path``
    and ``record`` plus the file's sha256 and the architecture to :func:`sidecar` (both
    byte-for-byte reproducible for the same weights: serialised in memory, keys sorted). Returns
    the sha256."""
    arch: dict[str, Any] = {"hidden": encoder.hidden, "embed_dim": encoder.embed_dim}
    state = {k: v.detach().cpu().clone() for k, v in encoder.state_dict().items()}
    blob = {"state_dict": state, "config": arch}
    if decoder is not None:
        arch["decoder"] = dict(decoder_arch or {})
        blob["decoder"] = {k: v.detach().cpu().clone() for k, v in decoder.state_dict().items()}
    buf = io.BytesIO()
    torch.save(blob, buf)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(buf.getvalue())
    digest = hashlib.sha256(buf.getvalue()).hexdigest()
    meta = {**record, "architecture": arch, "weights_file": path.name, "sha256": digest}
    sidecar(path).write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")
    return digest


def _check_hash(path: Path, required: bool) -> None:
    side = sidecar(path)
    if not side.is_file():
        if required:
            raise EncoderWeightsError(path, f"no hash record {side.name} beside the weights")
        return
    try:
        expected = json.loads(side.read_text())["sha256"]
    except (OSError, ValueError, KeyError, TypeError):
        raise EncoderWeightsError(side, "unreadable hash record (no 'sha256' entry)") from None
    actual = sha256_file(path)
    if actual != expected:
        raise EncoderWeightsError(path, f"sha256 {actual[:12]}... does not match "
                                        f"{side.name} ({str(expected)[:12]}...)")


def _load_blob(path: Path):
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # a damaged or foreign file: any unpickling / zip error
        raise EncoderWeightsError(path, f"unreadable weights file ({type(e).__name__})") from None


def _read_state(path: Path, enc: PointEncoder) -> dict:
    state = _load_blob(path)
    if isinstance(state, dict) and "state_dict" in state:
        state = state["state_dict"]
    want = {k: tuple(v.shape) for k, v in enc.state_dict().items()}
    got = {k: tuple(v.shape) for k, v in state.items()} if isinstance(state, dict) else {}
    if got != want:
        diff = sorted(set(want) ^ set(got)) or [k for k in want if want[k] != got[k]]
        k = diff[0]
        raise EncoderWeightsError(path, f"does not fit the encoder architecture (6 -> "
                                        f"{enc.hidden} x3 -> {enc.embed_dim}): '{k}' is "
                                        f"{got.get(k, 'missing')}, expected "
                                        f"{want.get(k, 'absent')}")
    return state


def load_encoder(spec: str, seed: int, device: torch.device | str = "cpu", hidden: int = 64,
                 embed_dim: int = 8) -> PointEncoder:
    """Build the point encoder.

    Args:
        spec: 'shipped' (the package's pretrained weights at :data:`SHIPPED_WEIGHTS`, checked
            against their sidecar hash), 'random' (a seeded random encoder), or a path to a
            weights file (its sidecar hash is checked when there is one).
        seed: seed of the random init.
    Returns:
        the encoder in eval mode on ``device``.
    Raises:
        EncoderWeightsError: missing or unreadable file, hash mismatch, wrong layer shapes.
    """
    enc = seeded_init_(PointEncoder(hidden, embed_dim), seed)
    if spec != "random":
        path = _checked_path(spec)
        enc.load_state_dict(_read_state(path, enc))
    return enc.to(device).eval()


def _checked_path(spec: str) -> Path:
    """The weights file of an ``encoder.weights`` spec ('shipped' or a path), present and
    matching its sidecar hash (required for the shipped weights)."""
    path = SHIPPED_WEIGHTS if spec == "shipped" else Path(spec)
    if not path.is_file():
        raise EncoderWeightsError(path, "point-encoder weights file not found")
    _check_hash(path, required=spec == "shipped")
    return path


def load_prior_decoder(spec: str, decoder: nn.Module, arch: dict) -> None:
    """Initialise ``decoder`` (the scene field's geometry decoder, architecture ``arch``: its
    ``hidden``, ``layers`` and ``point_input``) from the pretrained decoder stored with the
    encoder weights of ``spec`` (hash checked as in :func:`load_encoder`).

    Raises:
        EncoderWeightsError: 'random' weights, a file without a decoder (written before the
            decoder was shipped), or a decoder of another architecture.
    """
    if spec == "random":
        raise EncoderWeightsError("random", "a random encoder has no pretrained decoder "
                                            "(set encoder.init_decoder=false)")
    path = _checked_path(spec)
    blob = _load_blob(path)
    saved = blob.get("config", {}).get("decoder") if isinstance(blob, dict) else None
    if not isinstance(blob, dict) or "decoder" not in blob or not isinstance(saved, dict):
        raise EncoderWeightsError(path, "holds no pretrained geometry decoder (retrain it with "
                                        "pretrain-encoder, or set encoder.init_decoder=false)")
    want = {k: arch[k] for k in ("hidden", "layers", "point_input")}
    got = {k: saved.get(k) for k in want}
    if got != want:
        raise EncoderWeightsError(path, f"its decoder ({got}) does not fit the scene's geometry "
                                        f"decoder ({want}); set encoder.init_decoder=false or "
                                        f"match decoder.*")
    try:
        decoder.load_state_dict(blob["decoder"])
    except (RuntimeError, KeyError) as e:
        raise EncoderWeightsError(path, f"its decoder does not load ({str(e).splitlines()[0]})"
                                  ) from None
