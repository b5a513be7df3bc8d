"""Which frames a mapping step optimises, and co-visibility between frames.

The paper's strategy (no keyframes): every ``mapping.every`` frames, select up to 200 frames — the
``n_recent`` most recent, ``n_covisible`` drawn among earlier frames that share more than
``covis_threshold`` of their view with the current frame, and ``n_random`` drawn among all earlier
frames (against forgetting). Fewer when fewer exist; no frame twice.

The KF-strategy ablation: a keyframe every ``keyframe_every`` frames; each mapping step takes the
current frame, the ``kf_recent`` most recent keyframes and ``kf_covisible`` co-visible keyframes.

Co-visibility (as in NICE-SLAM / Co-SLAM): project a sample of each frame's back-projected pixels
into the current camera and count the fraction that land inside its image, in front of it.
"""

from __future__ import annotations

import torch
from torch import Tensor

from spslam.config import MappingConfig


def _draw(candidates: Tensor, k: int, gen: torch.Generator) -> Tensor:
    """Up to ``k`` distinct entries of ``candidates`` (1-D), uniformly at random."""
    if k <= 0 or candidates.numel() == 0:
        return candidates[:0]
    if candidates.numel() <= k:
        return candidates
    perm = torch.randperm(candidates.numel(), generator=gen)[:k]
    return candidates[perm]


def select_frames(current: int, covis: Tensor, cfg: MappingConfig,
                  gen: torch.Generator) -> Tensor:
    """Frame ids (sorted int64) to optimise at a mapping step after frame ``current``.

    Args:
        current: index of the newest frame; frames ``0..current`` exist.
        covis: (current + 1,) float co-visibility of every frame with the current one.
        cfg: mapping settings (n_recent, n_covisible, n_random, covis_threshold).
        gen: CPU generator driving the random draws.
    """
    if covis.shape != (current + 1,):
        raise ValueError(f"covis must have shape ({current + 1},), got {tuple(covis.shape)}")
    ids = torch.arange(current + 1)
    recent = ids[max(0, current + 1 - cfg.n_recent):]
    older = ids[: max(0, current + 1 - cfg.n_recent)]
    co_mask = covis[: older.numel()].cpu() > cfg.covis_threshold
    chosen_co = _draw(older[co_mask], cfg.n_covisible, gen)
    taken = torch.zeros(current + 1, dtype=torch.bool)
    taken[recent] = True
    taken[chosen_co] = True
    chosen_rand = _draw(ids[~taken], cfg.n_random, gen)
    return torch.cat([recent, chosen_co, chosen_rand]).sort().values


def select_keyframes(current: int, keyframes: Tensor, covis: Tensor, cfg: MappingConfig,
                     gen: torch.Generator) -> Tensor:
    """KF strategy: the current frame, the most recent keyframes and co-visible keyframes.

    Args:
        keyframes: (K,) int64 ids of the keyframes so far (ascending, all < current or == current).
        covis: (current + 1,) co-visibility of every frame with the current one.
    """
    kf = keyframes[keyframes != current]
    recent = kf[max(0, kf.numel() - cfg.kf_recent):]
    rest = kf[: max(0, kf.numel() - cfg.kf_recent)]
    co = rest[covis[rest].cpu() > cfg.covis_threshold] if rest.numel() else rest
    chosen = _draw(co, cfg.kf_covisible, gen)
    out = torch.cat([torch.tensor([current]), recent, chosen])
    return torch.unique(out).sort().values


def covisibility(points_cam: Tensor, valid: Tensor, poses: Tensor, current_pose: Tensor,
                 K: Tensor, width: int, height: int) -> Tensor:
    """Fraction of each frame's sample points that the current camera sees.

    Args:
        points_cam: (F, S, 3) sample points of F frames, in each frame's camera coordinates.
        valid: (F, S) bool, which samples are real (frames may have fewer than S).
        poses: (F, 4, 4) camera-to-world poses of those frames.
        current_pose: (4, 4) camera-to-world pose of the current frame.
        K: (3, 3) intrinsics; width, height: image size in pixels.
    Returns:
        (F,) fraction in [0, 1]; 0 for a frame without valid samples.
    """
    if points_cam.ndim != 3 or points_cam.shape[-1] != 3:
        raise ValueError(f"points_cam must be (F, S, 3), got {tuple(points_cam.shape)}")
    world = points_cam @ poses[:, :3, :3].transpose(1, 2) + poses[:, None, :3, 3]
    R, t = current_pose[:3, :3], current_pose[:3, 3]
    cam = (world - t) @ R  # R^T (p - t) for row vectors
    z = cam[..., 2]
    zs = z.clamp_min(1e-6)
    u = K[0, 0] * cam[..., 0] / zs + K[0, 2]
    v = K[1, 1] * cam[..., 1] / zs + K[1, 2]
    inside = (z > 1e-6) & (u >= -0.5) & (u < width - 0.5) & (v >= -0.5) & (v < height - 0.5)
    inside = inside & valid
    count = valid.sum(dim=1).clamp_min(1)
    return inside.sum(dim=1).to(points_cam.dtype) / count
