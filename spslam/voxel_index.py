"""The complete voxels of a sparse volume and a block index that finds them (see
:mod:`spslam.volume`).

A voxel is complete when its 8 corners are allocated; queries inside it are valid. Voxels are
stored in the order they became complete (append-only, like the volume's corner rows): their key
(that of their lowest corner) and the rows of their 8 corners, in arrays with spare rows
(:mod:`spslam.rowstore`).

**Lookup.** Space is cut into blocks of ``BLOCK**3`` voxels. A sorted array of the blocks that
hold a complete voxel is searched (a few thousand blocks instead of hundreds of thousands of
voxels: the search stays in cache), and a dense ``BLOCK**3`` slot table per block gives the
voxel, or -1. This replaces a binary search over all voxel keys, which was the largest single
operation of a tracking iteration.
"""

from __future__ import annotations

import torch
from torch import Tensor

from . import native
from .keys import CORNER_OFFSETS, pack_coords, search_keys, unpack_keys
from .rowstore import append_rows

__all__ = ["BLOCK", "VoxelIndex", "complete_voxels"]

BLOCK = 8
"""Voxels per block edge (a power of two)."""
_SHIFT = BLOCK.bit_length() - 1
_CELLS = BLOCK ** 3


def _block_and_cell(ijk: Tensor) -> tuple[Tensor, Tensor]:
    """Block keys (N,) and cell index inside the block (N,) of voxel indices ijk (N, 3)."""
    cell = ijk & (BLOCK - 1)
    cell = (cell[:, 0] * BLOCK + cell[:, 1]) * BLOCK + cell[:, 2]
    return pack_coords(ijk >> _SHIFT, check=False), cell  # >> floors negative indices too


class VoxelIndex:
    """Append-only complete voxels with a block lookup.

    Attributes:
        keys: (V,) int64 voxel keys, in the order the voxels were added.
        rows: (V, 8) int64 corner rows (:data:`CORNER_OFFSETS` order).
    """

    def __init__(self, device: torch.device | str):
        self.device = torch.device(device)
        self.keys = torch.zeros(0, dtype=torch.int64, device=self.device)
        self.rows = torch.zeros(0, 8, dtype=torch.int64, device=self.device)
        self._block_keys = torch.zeros(0, dtype=torch.int64, device=self.device)  # append order
        self._sorted_blocks = self._block_keys.clone()
        self._sorted_block_rows = self._block_keys.clone()
        self._slots = torch.zeros(0, dtype=torch.int32, device=self.device)  # (B * CELLS,)
        self._sorted: tuple[Tensor, Tensor] | None = None
        self._stores: dict[str, Tensor] = {}  # backing tensors of the arrays (spslam.rowstore)

    def __len__(self) -> int:
        return int(self.keys.numel())

    def add(self, keys: Tensor, rows: Tensor) -> None:
        """Append voxels (keys (M,) unique and not yet present, rows (M, 8))."""
        if keys.numel() == 0:
            return
        first = len(self)
        blocks, cell = _block_and_cell(unpack_keys(keys))
        _, found = self._find_blocks(blocks)
        fresh = torch.unique(blocks[~found])
        if fresh.numel():
            self._block_keys = self._append("block_keys", self._block_keys, fresh)
            self._slots = self._append("slots", self._slots,
                                       self._slots.new_full((fresh.numel() * _CELLS,), -1))
            self._sorted_blocks, self._sorted_block_rows = torch.sort(self._block_keys)
        block_rows, _ = self._find_blocks(blocks)
        self._slots[block_rows * _CELLS + cell] = torch.arange(
            first, first + keys.numel(), dtype=torch.int32, device=self.device)
        self.keys = self._append("keys", self.keys, keys)
        self.rows = self._append("rows", self.rows, rows)
        self._sorted = None

    def _append(self, name: str, current: Tensor, new: Tensor) -> Tensor:
        """``torch.cat([current, new])`` into the spare rows of its backing tensor."""
        self._stores[name], grown = append_rows(self._stores.get(name), current, new)
        return grown

    def _find_blocks(self, blocks: Tensor) -> tuple[Tensor, Tensor]:
        """Rows (0 where missing) and found flags of block keys."""
        sk = self._sorted_blocks
        if sk.numel() == 0:
            return torch.zeros_like(blocks), torch.zeros_like(blocks, dtype=torch.bool)
        pos = search_keys(sk, blocks).clamp_max(sk.numel() - 1)
        found = sk[pos] == blocks
        return torch.where(found, self._sorted_block_rows[pos], 0), found

    def find(self, ijk: Tensor) -> Tensor:
        """Voxel positions (N,) int64 of voxel indices ijk (N, 3) int64 (bounded by
        :func:`spslam.volume.point_voxels`), -1 where the voxel is not complete."""
        blocks, cell = _block_and_cell(ijk)
        block_rows, found = self._find_blocks(blocks)
        if self._slots.numel() == 0:
            return torch.full_like(cell, -1)
        slot = self._slots[block_rows * _CELLS + cell].long()
        return torch.where(found, slot, -1)

    def find_points(self, points: Tensor, voxel_size: float) -> Tensor:
        """Voxel positions (N,) int64 of world points (N, 3) (voxel ``floor(p / voxel_size)``),
        -1 where it is not complete or the point is not finite: :meth:`find` of
        :func:`spslam.volume.point_voxels` in one fused pass (:mod:`spslam.native`, CPU only)."""
        return native.voxel_find(points, voxel_size, *self.search_tables())

    def search_tables(self) -> tuple[Tensor, Tensor, Tensor]:
        """The sorted block keys, their rows and the int32 slot table: what
        :func:`spslam.native.voxel_find` (and the fused renderer) search."""
        return self._sorted_blocks, self._sorted_block_rows, self._slots

    def sorted(self) -> tuple[Tensor, Tensor]:
        """(keys (V,) sorted, rows (V, 8)) of all voxels."""
        if self._sorted is None:
            keys, order = torch.sort(self.keys)
            self._sorted = (keys, self.rows.index_select(0, order))
        return self._sorted


def complete_voxels(lookup, keys: Tensor) -> tuple[Tensor, Tensor]:
    """Those of the voxels with lowest-corner ``keys`` whose 8 corners ``lookup`` finds (a
    function of corner keys -> (rows, found)), and their corner rows (V, 8)."""
    if keys.numel() == 0:
        return keys, keys.new_zeros(0, 8)
    corners = pack_coords(unpack_keys(keys)[:, None, :] + CORNER_OFFSETS.to(keys.device))
    rows, found = lookup(corners)
    full = found.all(dim=1)
    return keys[full], rows[full]
