"""Integer voxel-corner coordinates packed into int64 keys (see :mod:`spslam.volume`).

A key packs 21 bits per axis with an offset of 2**20: about +-42 km at 4 cm voxels, no scene
bounds to configure. Sorting keys sorts coordinates lexicographically by (i, j, k).
"""

from __future__ import annotations

import torch
from torch import Tensor

from . import native

__all__ = ["CORNER_OFFSETS", "COORD_LIMIT", "pack_coords", "unpack_keys", "search_keys"]

_BITS = 21
COORD_LIMIT = 1 << (_BITS - 1)
_MASK = (1 << _BITS) - 1

CORNER_OFFSETS = torch.tensor([[a, b, c] for a in (0, 1) for b in (0, 1) for c in (0, 1)],
                              dtype=torch.int64)
"""(8, 3) int64 offsets from a voxel's index to its corners, in (a, b, c) lexicographic order."""


def pack_coords(ijk: Tensor, check: bool = True) -> Tensor:
    """Keys (...,) int64 of integer corner coordinates ijk (..., 3).

    Raises when a coordinate is out of range, unless ``check`` is False (callers that already
    bounded the coordinates; this avoids a device synchronisation)."""
    if ijk.shape[-1] != 3:
        raise ValueError(f"ijk must have shape (..., 3), got {tuple(ijk.shape)}")
    ijk = ijk.long() + COORD_LIMIT
    if check and ijk.numel() and (ijk.min() < 0 or ijk.max() > _MASK):
        raise ValueError(f"corner coordinates out of range +-{COORD_LIMIT}")
    return (ijk[..., 0] << (2 * _BITS)) | (ijk[..., 1] << _BITS) | ijk[..., 2]


def unpack_keys(keys: Tensor) -> Tensor:
    """Integer corner coordinates (..., 3) int64 of keys (...,); inverse of :func:`pack_coords`."""
    keys = keys.long()
    return torch.stack([(keys >> (2 * _BITS)) & _MASK, (keys >> _BITS) & _MASK, keys & _MASK],
                       dim=-1) - COORD_LIMIT


def search_keys(sorted_keys: Tensor, queries: Tensor) -> Tensor:
    """``torch.searchsorted(sorted_keys, queries)`` of int64 keys, by
    :func:`spslam.native.search_sorted` (one walk for sorted queries) where it applies."""
    pos = native.search_sorted(sorted_keys, queries)
    return torch.searchsorted(sorted_keys, queries.contiguous()) if pos is None else pos
