"""The global sparse volume V_g: trainable 8-dim embeddings at voxel corners near surfaces.

Conventions:

- **Grid.** Corner ``(i, j, k)`` (int64) sits at world position ``(i, j, k) * voxel_size``. Voxel
  ``(i, j, k)`` spans ``[i, i + 1) * voxel_size`` per axis; its 8 corners are ``(i, j, k) +
  CORNER_OFFSETS`` and its centre is ``(i + 0.5, j + 0.5, k + 0.5) * voxel_size``.
- **Keys.** A corner's key packs its coordinates into 63 bits, 21 bits per axis with an offset of
  2**20 (:func:`spslam.keys.pack_coords`): about +-42 km at 4 cm voxels, no scene bounds to
  configure. Sorting keys sorts corners lexicographically by (i, j, k).
- **Rows are append-only.** Corner storage (``keys``, ``embeddings``, ``weights``) grows by
  appending; a row keeps its index forever. The arrays are prefix views of backing tensors with
  spare rows (:mod:`spslam.rowstore`), so an append copies the new rows only. Growth replaces the
  ``embeddings`` parameter with a longer one (a longer view), so an optimiser must be rebuilt or
  have its state padded with zero rows. A sorted
  copy of the keys (``torch.searchsorted``) is the lookup index.
- **Allocation** happens only near observed surfaces: the corners that points encode into
  (:meth:`SparseVolume.fuse`) plus a dilation of them by a few voxels (:func:`dilate_keys`,
  :meth:`SparseVolume.allocate`), so that ray samples within the truncation band find all 8
  corners of their voxel. Dilation-only corners start with a zero embedding and zero weight; the
  first encoded code to reach such a corner replaces its value (fusion with weight 0). With
  ``volume.band_init='projective'`` the field gives them a code from the first frame that sees
  them (:meth:`spslam.field.SceneField.integrate`) and marks them ``settled``.
- **Query.** Trilinear interpolation of the 8 corner embeddings; a point whose voxel misses any
  corner is invalid (free space) and gets zeros. Differentiable w.r.t. the embeddings and the
  point coordinates: a block index of the complete voxels (:mod:`spslam.voxel_index`, extended
  after each growth) gives each point its voxel's 8 corner rows, and
  :func:`spslam.gather.weighted_gather` does the weighted sum (deterministic on the CPU). On the
  CPU the fused kernels of :mod:`spslam.native` do the search and the interpolation, forward and
  backward, in one pass each (equal to float rounding, tested).
- **Memory** grows with the surface: corners, complete voxels and the index's 8^3-voxel blocks
  (those holding a complete voxel) are all stored sparsely.
"""

from __future__ import annotations

import threading

import torch
from torch import Tensor, nn

from . import native
from .gather import weighted_gather
from .keys import COORD_LIMIT, CORNER_OFFSETS, pack_coords, search_keys, unpack_keys
from .rowstore import append_rows, compact
from .voxel_index import VoxelIndex, complete_voxels

__all__ = ["CORNER_OFFSETS", "pack_coords", "unpack_keys", "dilate_keys", "point_voxels",
           "SparseVolume"]

_INDEX_LOCK = threading.Lock()
"""Serialises building and extending voxel indices (a module lock: volumes stay copyable)."""


def point_voxels(points: Tensor, voxel_size: float) -> tuple[Tensor, Tensor, Tensor]:
    """Enclosing voxel of each point.

    Args:
        points: (N, 3) world coordinates.
    Returns:
        base (N, 3) int64 voxel index, frac (N, 3) position inside the voxel in [0, 1) (keeps the
        gradient w.r.t. the points), finite (N,) bool. Non-finite or out-of-range points get
        base 0 and finite False.
    """
    if points.ndim != 2 or points.shape[-1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {tuple(points.shape)}")
    g = points / voxel_size
    finite = torch.isfinite(g).all(-1) & (g.abs() < COORD_LIMIT - 2).all(-1)
    g = torch.where(finite[:, None], g, torch.zeros_like(g))
    base = torch.floor(g.detach())
    return base.long(), g - base, finite


def trilinear_weights(frac: Tensor) -> Tensor:
    """(M, 8) trilinear weights of a voxel's corners (:data:`CORNER_OFFSETS` order) at the
    positions ``frac`` (M, 3) inside it."""
    off = CORNER_OFFSETS.to(frac.device, frac.dtype)
    f = frac[:, None, :]
    return (off * f + (1 - off) * (1 - f)).prod(dim=-1)


def dilate_keys(keys: Tensor, radius: int) -> Tensor:
    """Sorted unique keys of all corners within ``radius`` (per axis, a cube) of the given ones.

    Separable: dilate along x, then y, then z, deduplicating in between.
    """
    keys = torch.unique(keys.long())
    if radius <= 0 or keys.numel() == 0:
        return keys
    steps = torch.arange(-radius, radius + 1, device=keys.device)
    for axis in range(3):
        ijk = unpack_keys(keys)[:, None, :].repeat(1, steps.numel(), 1)
        ijk[..., axis] += steps
        keys = torch.unique(pack_coords(ijk.reshape(-1, 3)))
    return keys


class SparseVolume(nn.Module):
    """Sparse corner embeddings with weights; see the module docstring for the conventions.

    State (all in ``state_dict()``, plain tensors): ``keys`` (K,) int64 in row order,
    ``embeddings`` (K, D) parameter, ``weights`` (K,) fusion weights, ``settled`` (K,) bool
    (the corner's code came from data: encoded, or set from a frame's projective TSDF, see
    :meth:`spslam.field.SceneField.integrate`) and ``marks``, the row counts before the last
    integrations (the rows a projective band init still checks).
    """

    # buffers (register_buffer)
    keys: Tensor
    weights: Tensor
    prior: Tensor
    banded: Tensor
    settled: Tensor
    marks: Tensor
    _sorted_keys: Tensor
    _sorted_rows: Tensor

    def __init__(self, voxel_size: float = 0.04, embed_dim: int = 8,
                 device: torch.device | str = "cpu", dtype: torch.dtype = torch.float32):
        super().__init__()
        self.voxel_size = float(voxel_size)
        self.embed_dim = int(embed_dim)
        self.register_buffer("keys", torch.zeros(0, dtype=torch.int64, device=device))
        self.register_buffer("weights", torch.zeros(0, dtype=dtype, device=device))
        self.embeddings = nn.Parameter(torch.zeros(0, embed_dim, dtype=dtype, device=device))
        self.register_buffer("prior", torch.zeros(0, embed_dim, dtype=dtype, device=device))
        # rows whose band (allocate(dilate_keys(...))) is known to be allocated: a frame's corners
        # need dilating only when they are not (see SceneField.integrate); derived, not saved
        self.register_buffer("banded", torch.zeros(0, dtype=torch.bool, device=device),
                             persistent=False)
        self.register_buffer("settled", torch.zeros(0, dtype=torch.bool, device=device))
        self.register_buffer("marks", torch.zeros(0, dtype=torch.int64, device=device))
        self.register_buffer("_sorted_keys", self.keys.clone(), persistent=False)
        self.register_buffer("_sorted_rows", self.keys.clone(), persistent=False)
        self._vox: VoxelIndex | None = None  # the complete voxels, see _voxel_index
        self._pending: list[Tensor] = []  # keys appended since the voxel table was last updated
        # the backing tensors of the row arrays (spslam.rowstore): appends write their spare rows
        self._stores: dict[str, Tensor] = {}

    # ----------------------------------------------------------------- lookup
    @property
    def num_corners(self) -> int:
        """K, the allocated corners."""
        return int(self.keys.numel())

    def lookup(self, keys: Tensor) -> tuple[Tensor, Tensor]:
        """Rows of keys (any shape): rows (same shape) int64 (0 where missing), found bool."""
        sk = self._sorted_keys
        if sk.numel() == 0:
            return torch.zeros_like(keys), torch.zeros_like(keys, dtype=torch.bool)
        pos = search_keys(sk, keys).clamp_max(sk.numel() - 1)
        found = sk[pos] == keys
        rows = torch.where(found, self._sorted_rows[pos], torch.zeros_like(pos))
        return rows, found

    def _apply(self, fn, recurse=True):
        self._vox = None  # rebuilt on the new device
        self._stores = {}  # the row arrays may be new tensors: the next growth makes new stores
        return super()._apply(fn, recurse)

    def _save_to_state_dict(self, destination, prefix, keep_vars):
        """The row arrays saved as their rows only (they are views into larger backing tensors,
        whose spare rows ``torch.save`` would otherwise write too)."""
        super()._save_to_state_dict(destination, prefix, keep_vars)
        if not keep_vars:
            for name in self._stores:
                if prefix + name in destination:
                    destination[prefix + name] = compact(destination[prefix + name])

    def _reindex(self) -> None:
        # rows are append-only, so the voxel index stays valid: _voxel_index extends it
        self._sorted_keys, order = torch.sort(self.keys)
        self._sorted_rows = order

    # ----------------------------------------------------------------- growth
    def _append(self, keys: Tensor, codes: Tensor, weights: Tensor) -> None:
        """Append corners (``keys`` unique, none allocated yet) and update the lookup index."""
        n_old = self.num_corners
        merged = None
        if self._sorted_keys.numel() == n_old:  # the index is current: merge the new keys in
            merged = native.merge_sorted(self._sorted_keys, self._sorted_rows, keys.long(), n_old)
        weights = weights.to(self.weights)
        grown = {}
        for name, rows in (("embeddings", codes), ("prior", codes), ("keys", keys.long()),
                           ("weights", weights),
                           ("banded", self.banded.new_zeros(keys.numel())),
                           ("settled", weights > 0)):
            self._stores[name], grown[name] = append_rows(self._stores.get(name),
                                                          getattr(self, name), rows)
        self.embeddings = nn.Parameter(grown.pop("embeddings"),
                                       requires_grad=self.embeddings.requires_grad)
        for name, t in grown.items():
            setattr(self, name, t)
        self._pending.append(keys.long())
        if merged is None:
            self._reindex()
        else:
            self._sorted_keys, self._sorted_rows = merged

    @torch.no_grad()
    def fuse(self, keys: Tensor, codes: Tensor, weights: Tensor, fusion: bool = True,
             mode: str = "average") -> int:
        """Fuse one frame's encoded corners V_m (with weights W_m) into V_g.

        Existing corners: ``V_g = (V_g W_g + V_m W_m) / (W_g + W_m)``, ``W_g += W_m`` (unchanged
        where ``W_g + W_m == 0``); with ``fusion=False`` they are left untouched. New corners are
        appended with their code and weight. The ``prior`` buffer keeps this average of the
        encoded codes alone; ``mode='residual'`` applies the equation to the prior and moves the
        embeddings by the prior's change (``V_g += P_new - P_old``), keeping what mapping
        optimised on top of it; ``mode='average'`` applies it to the embeddings themselves.

        Args:
            keys: (M,) unique int64 corner keys; codes: (M, D); weights: (M,) >= 0.
        Returns:
            the number of corners appended.
        """
        if keys.ndim != 1 or codes.shape != (keys.shape[0], self.embed_dim) \
                or weights.shape != keys.shape:
            raise ValueError(f"fuse expects keys (M,), codes (M, {self.embed_dim}), weights (M,); "
                             f"got {tuple(keys.shape)}, {tuple(codes.shape)}, "
                             f"{tuple(weights.shape)}")
        keys = keys.to(self.keys.device).long()
        codes = codes.to(self.embeddings).detach()
        weights = weights.to(self.weights).detach()
        rows, found = self.lookup(keys)
        if mode not in ("average", "residual"):
            raise ValueError(f"fusion mode must be 'average' or 'residual', got {mode!r}")
        if fusion and bool(found.any()):
            r, c, w = rows[found], codes[found], weights[found]
            wg = self.weights[r]
            total = wg + w

            def average(v: Tensor) -> Tensor:
                fused = (v * wg[:, None] + c * w[:, None]) / total.clamp_min(1e-12)[:, None]
                return torch.where(total[:, None] > 0, fused, v)

            vg, pg = self.embeddings.data[r], self.prior[r]
            pn = average(pg)
            self.embeddings.data[r] = average(vg) if mode == "average" else vg + (pn - pg)
            self.prior[r] = pn
            self.weights[r] = total
            self.settled[r] |= total > 0
        new = ~found
        n_new = int(new.sum())
        if n_new:
            self._append(keys[new], codes[new], weights[new])
        return n_new

    @torch.no_grad()
    def allocate(self, keys: Tensor, init_std: float = 0.0,
                 generator: torch.Generator | None = None) -> int:
        """Allocate the corners among ``keys`` (any shape, int64) that are missing, with zero
        weight and a zero embedding, or with ``init_std > 0`` one drawn from N(0, init_std) with
        the CPU ``generator`` (in sorted key order). Returns the number of corners appended."""
        keys = torch.unique(keys.to(self.keys.device).long().reshape(-1))
        _, found = self.lookup(keys)
        return self._append_zero(keys[~found], init_std, generator)

    @torch.no_grad()
    def allocate_band(self, keys: Tensor, radius: int, init_std: float = 0.0,
                      generator: torch.Generator | None = None) -> int:
        """``allocate(dilate_keys(keys, radius), init_std, generator)``: the same corners
        appended in the same order, found on the CPU by sorted merges in C
        (:func:`spslam.native.dilate_missing`) instead of sorting every shifted copy."""
        keys = torch.unique(keys.to(self.keys.device).long().reshape(-1))
        new = native.dilate_missing(keys, int(radius), self._sorted_keys)
        if new is None:
            return self.allocate(dilate_keys(keys, radius), init_std, generator)
        return self._append_zero(new, init_std, generator)

    def _append_zero(self, new: Tensor, init_std: float, generator: torch.Generator | None
                     ) -> int:
        """Append the missing corners ``new`` (sorted) with zero weight and a zero (or drawn)
        embedding; returns their number."""
        if new.numel():
            emb = torch.zeros(new.numel(), self.embed_dim)
            if init_std > 0:
                emb = torch.randn(new.numel(), self.embed_dim, generator=generator) * init_std
            self._append(new, emb, torch.zeros(new.numel()))
        return int(new.numel())

    # ----------------------------------------------------------------- query
    def query(self, points: Tensor) -> tuple[Tensor, Tensor]:
        """Trilinear interpolation of the corner embeddings.

        Args:
            points: (N, 3) world coordinates.
        Returns:
            feat (N, D) (zeros where invalid), valid (N,) bool: all 8 corners of the point's voxel
            are allocated (and the point is finite). Never raises for far or non-finite points.
        """
        feat, idx, valid = self.query_valid(points)
        out = feat.new_zeros(points.shape[0], self.embed_dim)
        return out.index_put((idx,), feat), valid

    def query_dense(self, points: Tensor) -> tuple[Tensor, Tensor]:
        """:meth:`query` without a host sync (no compaction of the valid points): feat (N, D),
        zeros where invalid, and valid (N,). Invalid points take no gradient (their weights are
        zero and their fractions replaced by 0, so a non-finite point cannot spread NaN)."""
        base, frac, finite = point_voxels(points, self.voxel_size)
        vox = self._voxel_index()
        if len(vox) == 0 or points.shape[0] == 0:
            valid = torch.zeros(points.shape[0], dtype=torch.bool, device=points.device)
            zeros = self.embeddings.new_zeros(points.shape[0], self.embed_dim)
            return zeros + 0 * frac.sum(), valid
        pos = vox.find(base)
        valid = (pos >= 0) & finite
        rows = vox.rows.index_select(0, pos.clamp_min(0))  # (N, 8)
        frac = torch.where(finite[:, None], frac, torch.zeros_like(frac))
        w = torch.where(valid[:, None], trilinear_weights(frac), 0.0)
        return weighted_gather(self.embeddings, rows, w), valid

    def query_valid(self, points: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """:meth:`query` computed for the valid points only (most ray samples lie in free space,
        outside the allocated band, and need neither the gather nor its backward pass).

        Returns:
            feat (M, D) of the valid points, idx (M,) their indices in ``points``, valid (N,).
        """
        vox = self._voxel_index()
        if len(vox) and points.shape[0] and native.usable(self.embeddings, points):
            pos = vox.find_points(points, self.voxel_size)
            valid = pos >= 0
            idx = torch.nonzero(valid).squeeze(1)
            feat = native.trilerp(
                self.embeddings,
                points.index_select(0, idx),
                vox.rows,
                pos.index_select(0, idx),
                self.voxel_size,
            )
            return feat, idx, valid
        base, frac, finite = point_voxels(points, self.voxel_size)
        if len(vox) == 0 or points.shape[0] == 0:
            valid = torch.zeros(points.shape[0], dtype=torch.bool, device=points.device)
            idx = torch.zeros(0, dtype=torch.int64, device=points.device)
            return self.embeddings.new_zeros(0, self.embed_dim) + 0 * frac.sum(), idx, valid
        pos = vox.find(base)  # base is bounded by point_voxels
        valid = (pos >= 0) & finite
        idx = torch.nonzero(valid).squeeze(1)
        rows = vox.rows.index_select(0, pos.index_select(0, idx))  # (M, 8)
        w = trilinear_weights(frac.index_select(0, idx))
        return weighted_gather(self.embeddings, rows, w), idx, valid

    @torch.no_grad()
    def encoded(self, points: Tensor) -> Tensor:
        """(N,) bool: the point's voxel has all 8 corners allocated and settled (encoded, or
        given a code from a frame's projective TSDF): some frame observed the region, it is not
        only the dilation band around a surface."""
        base, _, finite = point_voxels(points, self.voxel_size)
        vox = self._voxel_index()
        if len(vox) == 0 or points.shape[0] == 0:
            return torch.zeros(points.shape[0], dtype=torch.bool, device=points.device)
        pos = vox.find(base)
        rows = vox.rows.index_select(0, pos.clamp_min(0))  # (N, 8)
        return (pos >= 0) & finite & self.settled[rows].all(dim=1)

    def push_mark(self, window: int) -> None:
        """Record the row count before an integration, keeping the last ``window``."""
        now = torch.tensor([self.num_corners], dtype=torch.int64, device=self.keys.device)
        self.marks = torch.cat([self.marks, now])[-window:]

    def _voxel_index(self) -> VoxelIndex:
        """The complete voxels (:class:`spslam.voxel_index.VoxelIndex`).

        Built in full once (and after a load or a device move), then extended after each growth:
        rows never move and corners are never removed, so a complete voxel stays complete with
        the same rows, and a voxel completed by a growth has one of the appended corners. Only the
        voxels around those corners are checked and added; the set equals a full rebuild's.
        """
        with _INDEX_LOCK:  # queries of concurrent ray groups (spslam.raygroups)
            return self._update_voxel_index()

    def _update_voxel_index(self) -> VoxelIndex:
        if self._vox is None:
            self._pending = []
            self._vox = VoxelIndex(self.keys.device)
            self._vox.add(*complete_voxels(self.lookup, self._sorted_keys))
        elif self._pending:
            new = unpack_keys(torch.cat(self._pending))
            self._pending = []
            cand = torch.unique(
                pack_coords((new[:, None, :] - CORNER_OFFSETS.to(new.device)).reshape(-1, 3))
            )
            self._vox.add(*complete_voxels(self.lookup, cand))
        return self._vox

    def _voxel_table(self) -> tuple[Tensor, Tensor]:
        """Sorted keys (V,) of the complete voxels and the rows (V, 8) of their corners (a
        voxel's key is that of its lowest corner)."""
        return self._voxel_index().sorted()

    def forward(self, points: Tensor) -> tuple[Tensor, Tensor]:
        """Same as :meth:`query`."""
        return self.query(points)

    # ----------------------------------------------------------------- inspection
    def voxel_indices(self) -> Tensor:
        """(V, 3) int64 indices of the complete voxels (all 8 corners allocated), sorted."""
        return unpack_keys(self._voxel_table()[0])

    def voxel_centres(self) -> Tensor:
        """(V, 3) world centres of the complete voxels (for meshing)."""
        return (self.voxel_indices().to(self.weights.dtype) + 0.5) * self.voxel_size

    @property
    def num_voxels(self) -> int:
        """Complete voxels: those whose 8 corners are allocated (queries inside them are valid)."""
        return len(self._voxel_index())

    def bounds(self) -> tuple[Tensor, Tensor] | None:
        """World bounding box (bmin (3,), bmax (3,)) of the allocated corners; None when empty."""
        if self.num_corners == 0:
            return None
        ijk = unpack_keys(self.keys).to(self.weights.dtype) * self.voxel_size
        return ijk.min(dim=0).values, ijk.max(dim=0).values

    @property
    def nbytes(self) -> int:
        """Bytes held by the stored tensors (including the lookup index)."""
        ts = (
            self.keys,
            self.weights,
            self.embeddings,
            self.prior,
            self.settled,
            self._sorted_keys,
            self._sorted_rows,
        )
        return sum(t.numel() * t.element_size() for t in ts)

    # ----------------------------------------------------------------- state
    def _load_from_state_dict(
        self, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs
    ):
        """Load tensors of any size (the volume's shape is data, not architecture)."""
        names = ("keys", "weights", "embeddings")
        for name in names:
            if prefix + name not in state_dict:
                missing_keys.append(prefix + name)
        if any(prefix + n not in state_dict for n in names):
            return
        keys = state_dict[prefix + "keys"].to(self.keys.device).long()
        emb = state_dict[prefix + "embeddings"]
        wts = state_dict[prefix + "weights"]
        if emb.shape != (keys.numel(), self.embed_dim) or wts.shape != keys.shape:
            error_msgs.append(
                f"{prefix}: inconsistent volume shapes {tuple(keys.shape)}, "
                f"{tuple(emb.shape)}, {tuple(wts.shape)}"
            )
            return
        self.keys = keys.clone()
        self.weights = wts.to(self.weights).clone()
        self.embeddings = nn.Parameter(
            emb.to(self.embeddings).clone(), requires_grad=self.embeddings.requires_grad
        )
        prior = state_dict.get(prefix + "prior")  # absent in models saved before it existed
        if prior is not None and prior.shape != emb.shape:
            error_msgs.append(
                f"{prefix}: prior {tuple(prior.shape)} does not match the "
                f"embeddings {tuple(emb.shape)}"
            )
            return
        self.prior = (emb if prior is None else prior).to(self.embeddings).detach().clone()
        self.banded = self.weights > 0  # encoded corners had their band allocated then
        settled = state_dict.get(prefix + "settled")  # absent in models saved before it existed
        self.settled = (self.banded.clone() if settled is None or settled.shape != keys.shape
                        else settled.to(self.keys.device, torch.bool).clone())
        marks = state_dict.get(prefix + "marks")
        self.marks = (torch.zeros(0, dtype=torch.int64, device=self.keys.device) if marks is None
                      else marks.to(self.keys.device, torch.int64).clone())
        self._reindex()
        self._vox, self._pending, self._stores = None, [], {}
        for key in state_dict:
            if key.startswith(prefix) and key[len(prefix) :] not in names + ("prior", "settled",
                                                                             "marks"):
                unexpected_keys.append(key)
