"""Pretraining of the point encoder (BNV-Fusion's recipe) on procedural shapes, in memory.

Each training example is one depth view of a random shape (:mod:`spslam.shapes`), clean or with
Kinect-like noise. It goes through the SLAM pass's own code path:
:func:`spslam.encoder.frame_points` (back-projection and the finite-difference normals) and
:func:`spslam.encoder.encode_frame` (codes mean-pooled at the 4 cm voxel corners of the points).
In every voxel that holds a point (so all its 8 corners are encoded), ``queries_per_voxel``
uniform points are labelled with the shape's exact SDF, truncated at ``truncation`` and
normalised by it (the scene field's TSDF convention). The auxiliary decoder predicts that TSDF
from the trilinear interpolation of the 8 corner codes at the query, exactly as the scene field's
geometry decoder does (:func:`spslam.field.geometry_decoder`: same width, depth, point input and
tanh), so the trained decoder can initialise the field's and the codes are decoded right from the
first frame, in every orientation. Loss: L1 on the normalised TSDF + ``code_reg`` x the mean L2
norm of the codes; Adam.

Determinism: one seed, CPU generators only, ``torch.use_deterministic_algorithms`` and a fixed
thread count: the same config gives the same weights bit for bit on the same machine.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable, Literal

import torch
from torch import Tensor

from .checked import Checked, Fraction, NonNeg, NonNegInt, Pos, PosInt
from .encoder import PointEncoder, encode_frame, frame_points, seeded_init_
from .field import geometry_decoder, point_features
from .shapes import (
    SDF,
    crop_intrinsics,
    kinect_noise,
    look_at,
    random_shape,
    render_depth,
    surface_point,
)
from .volume import CORNER_OFFSETS, pack_coords, point_voxels, trilinear_weights, unpack_keys

__all__ = ["PretrainConfig", "PretrainResult", "View", "make_view", "pretrain"]


@dataclass(frozen=True)
class PretrainConfig(Checked):
    seed: NonNegInt = 0
    """One seed drives the shapes, views, queries and inits."""
    threads: PosInt = 1
    """torch intra-op threads (fixed, for reproducible numbers; 1 is as fast as 2 for these small
    matrices on a busy 2-core machine)."""
    steps: NonNegInt = 1200
    """Optimiser steps."""
    views_per_step: PosInt = 4
    """Depth views (one random shape each) per step."""
    width: PosInt = 64
    """Width of a view in pixels: a crop of a Kinect-like 640x480 image, so the point density is
    the SLAM pass's."""
    height: PosInt = 48
    """Height of a view in pixels."""
    focal: Pos = 525.0
    """Focal length of the views in pixels (Kinect-like)."""
    depth_min: Pos = 0.5
    """Nearest camera distance to the viewed surface point, metres."""
    depth_max: Pos = 2.5
    """Farthest camera distance to the viewed surface point, metres."""
    noisy_fraction: Fraction = 0.5
    """Fraction of the views with Kinect-like depth noise."""
    queries_per_voxel: PosInt = 8
    """SDF query points drawn uniformly in every voxel that holds a point."""
    voxel_size: Pos = 0.04
    """Voxel edge, metres (the SLAM volume's)."""
    truncation: Pos = 0.08
    """SDF truncation, metres (the SLAM volume's); targets are sdf / truncation in [-1, 1]."""
    normal_radius_px: PosInt = 2
    """Finite-difference radius of the normals (the SLAM pass's)."""
    full_weight_points: PosInt = 32
    """Corner weight normaliser, as the SLAM pass's (the weights are not used by the loss)."""
    hidden: PosInt = 64
    """Hidden width of the encoder (6 -> 64 -> 64 -> 64 -> 8)."""
    embed_dim: PosInt = 8
    """Code dimension."""
    decoder_hidden: PosInt = 32
    """Hidden width of the auxiliary decoder (the scene field's geometry decoder's)."""
    decoder_layers: PosInt = 2
    """Hidden layers of the auxiliary decoder (the geometry decoder's)."""
    point_input: Literal["none", "world", "periodic"] = "none"
    """The decoder's point input beside the code (``decoder.point_input`` of the scan recipe
    that the decoder is to initialise)."""
    lr: Pos = 1e-3
    """Adam learning rate (encoder and decoder) at the first step."""
    lr_final: Fraction = 0.1
    """The rate falls along a cosine to this fraction of ``lr`` at the last step, so the final
    weights settle instead of stopping at a random point of constant-rate noise."""
    code_reg: NonNeg = 0.001
    """Weight of the mean code norm in the loss."""
    val_views: PosInt = 64
    """Fixed validation views (drawn from seed + 1)."""
    val_every: PosInt = 50
    """Validate every this many steps (and after the last)."""


@dataclass
class View:
    """One training example: the encoder's input points and the labelled queries."""

    points: Tensor
    """(N, 3) world points, float32."""
    normals: Tensor
    """(N, 3) world normals, float32."""
    queries: Tensor
    """(M, 3) world query points inside the voxels that hold points, float32."""
    targets: Tensor
    """(M,) normalised truncated SDF at the queries, float32."""


@dataclass
class PretrainResult:
    encoder: PointEncoder
    decoder: torch.nn.Module
    train_loss: list[float]
    """Total loss per step."""
    val_steps: list[int] = field(default_factory=list)
    val_l1: list[float] = field(default_factory=list)
    """Validation L1 (normalised TSDF) at ``val_steps``."""
    val_total: list[float] = field(default_factory=list)
    """Validation total loss (L1 + code_reg x code norm) at ``val_steps``."""
    seconds: float = 0.0


def _labels(f: SDF, points: Tensor, cfg: PretrainConfig, gen: torch.Generator
            ) -> tuple[Tensor, Tensor]:
    base = point_voxels(points, cfg.voxel_size)[0]
    vox = unpack_keys(torch.unique(pack_coords(base))).to(torch.float64)
    u = torch.rand(vox.shape[0], cfg.queries_per_voxel, 3, generator=gen, dtype=torch.float64)
    q = ((vox[:, None, :] + u) * cfg.voxel_size).reshape(-1, 3)
    return q.float(), (f(q) / cfg.truncation).clamp(-1.0, 1.0).float()


def interpolate_codes(keys: Tensor, codes: Tensor, points: Tensor, voxel_size: float) -> Tensor:
    """Trilinear interpolation (M, D) at ``points`` (M, 3) of the codes (K, D) at the sorted
    corner keys (K,) (the scene volume's convention; a missing corner counts as a zero code).
    Differentiable w.r.t. the codes."""
    base, frac, _ = point_voxels(points, voxel_size)
    ck = pack_coords(base[:, None, :] + CORNER_OFFSETS.to(base.device))  # (M, 8)
    idx = torch.searchsorted(keys, ck).clamp_max(keys.numel() - 1)
    w = trilinear_weights(frac.to(codes.dtype)) * (keys[idx] == ck)
    return (codes[idx] * w[..., None]).sum(1)


def make_view(cfg: PretrainConfig, gen: torch.Generator) -> View:
    """Draw a shape, a camera and (maybe) noise; back-project, find corners, label queries."""
    f, size = random_shape(gen)
    target, normal = surface_point(f, size, gen)
    T = look_at(target, normal, gen, (cfg.depth_min, cfg.depth_max))
    K = crop_intrinsics(cfg.width, cfg.height, cfg.focal)
    depth, cos = render_depth(f, K, T, cfg.width, cfg.height)
    if float(torch.rand(1, generator=gen, dtype=torch.float64)) < cfg.noisy_fraction:
        depth = kinect_noise(depth, cos, gen)
    pts, nrm = frame_points(depth.float(), K.float(), T.float(), 0.1, 10.0, cfg.normal_radius_px)
    queries, targets = _labels(f, pts, cfg, gen)
    return View(pts, nrm, queries, targets)


def _loss(view: View, encoder: PointEncoder, decoder: torch.nn.Module, cfg: PretrainConfig
          ) -> tuple[Tensor, Tensor] | None:
    """(total, l1) of one view; None when the view has no point."""
    if view.points.shape[0] == 0:
        return None
    keys, codes, _ = encode_frame(view.points, view.normals, cfg.voxel_size, encoder,
                                  cfg.full_weight_points)
    emb = interpolate_codes(keys, codes, view.queries, cfg.voxel_size)
    x = torch.cat([emb, point_features(view.queries, cfg.point_input, cfg.voxel_size)], dim=-1)
    pred = torch.tanh(decoder(x)[:, 0])
    l1 = (pred - view.targets).abs().mean()
    return l1 + cfg.code_reg * codes.norm(dim=-1).mean(), l1


def _validate(views: list[View], encoder, decoder, cfg: PretrainConfig) -> tuple[float, float]:
    totals, l1s = [], []
    with torch.no_grad():
        for v in views:
            out = _loss(v, encoder, decoder, cfg)
            if out is not None:
                totals.append(float(out[0]))
                l1s.append(float(out[1]))
    return sum(l1s) / max(len(l1s), 1), sum(totals) / max(len(totals), 1)


def _step(batch: list[View], encoder, decoder, opt, cfg: PretrainConfig) -> float:
    losses = [out[0] for v in batch if (out := _loss(v, encoder, decoder, cfg)) is not None]
    if not losses:
        return float("nan")
    loss = torch.stack(losses).mean()
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()
    return float(loss.detach())


def _rate(cfg: PretrainConfig, done: int) -> float:
    """Learning rate after ``done`` steps: cosine from ``lr`` (0 done) to ``lr * lr_final``
    (``steps - 1`` done, the last step's)."""
    t = min(done / max(cfg.steps - 1, 1), 1.0)
    return cfg.lr * (cfg.lr_final + (1 - cfg.lr_final) * 0.5 * (1 + math.cos(math.pi * t)))


def pretrain(cfg: PretrainConfig, progress: Callable[[int, int, float], None] | None = None
             ) -> PretrainResult:
    """Train the point encoder and its auxiliary decoder from scratch.

    Args:
        cfg: the recipe.
        progress: called as ``progress(step, steps, train_loss)`` after every step.
    Returns:
        the trained modules (eval mode) and the loss curves.
    """
    if cfg.steps < 1 or cfg.views_per_step < 1 or cfg.val_every < 1:
        raise ValueError(f"steps, views_per_step and val_every must be >= 1: {cfg}")
    threads, deterministic = torch.get_num_threads(), torch.are_deterministic_algorithms_enabled()
    torch.set_num_threads(max(int(cfg.threads), 1))
    torch.use_deterministic_algorithms(True)
    try:
        return _train(cfg, progress)
    finally:  # leave the process's torch settings as they were
        torch.set_num_threads(threads)
        torch.use_deterministic_algorithms(deterministic)


def _train(cfg: PretrainConfig, progress) -> PretrainResult:
    t0 = time.perf_counter()
    encoder = seeded_init_(PointEncoder(cfg.hidden, cfg.embed_dim), cfg.seed)
    decoder = seeded_init_(geometry_decoder(cfg.embed_dim, cfg.decoder_hidden,
                                            cfg.decoder_layers, cfg.point_input), cfg.seed + 1)
    opt = torch.optim.Adam(list(encoder.parameters()) + list(decoder.parameters()), lr=cfg.lr)
    val_gen = torch.Generator().manual_seed(cfg.seed + 1)
    val = [make_view(cfg, val_gen) for _ in range(cfg.val_views)]
    gen = torch.Generator().manual_seed(cfg.seed)
    res = PretrainResult(encoder, decoder, [])

    def validate(step: int) -> None:
        l1, total = _validate(val, encoder, decoder, cfg)
        res.val_steps.append(step)
        res.val_l1.append(l1)
        res.val_total.append(total)

    validate(0)
    for step in range(1, cfg.steps + 1):
        batch = [make_view(cfg, gen) for _ in range(cfg.views_per_step)]
        res.train_loss.append(_step(batch, encoder, decoder, opt, cfg))
        for g in opt.param_groups:  # the rate of the next step
            g["lr"] = _rate(cfg, step)
        if step % cfg.val_every == 0 or step == cfg.steps:
            validate(step)
        if progress is not None:
            progress(step, cfg.steps, res.train_loss[-1])
    encoder.eval()
    decoder.eval()
    res.seconds = time.perf_counter() - t0
    return res
