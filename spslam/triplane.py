"""The colour feature tri-plane Omega = {Omega_xy, Omega_xz, Omega_yz}, growing with the scene.

Conventions:

- **Grid.** Plane values live at grid vertices; vertex ``n`` of axis ``a`` sits at world coordinate
  ``n * cell``. The box covers vertex indices ``origin[a] .. origin[a] + size[a] - 1`` per axis
  (``origin`` and ``size`` are (3,) int64). Growing keeps every existing value at its world
  position.
- **Storage.** The three planes are one flat parameter ``features`` (R, C), rows
  ``[xy | xz | yz]``; plane (a, b) is row-major (size[a], size[b]): the value at vertex (i, j)
  is row ``offset + i * size[b] + j``. :meth:`Triplane.plane` gives (size[a], size[b], C) views.
- **Query.** ``f(p) = f_xy(p) + f_xz(p) + f_yz(p)``, each bilinear in its plane. A plane vertex
  outside the box contributes zero (as ``grid_sample``'s zero padding), so points far outside get
  zeros and never raise. Implemented with ``grid_sample``'s kernels (bilinear, zero padding,
  ``align_corners=True``) on each plane, in one autograd function (:class:`_PlaneSum`) that
  writes the three planes' gradients into one buffer: differentiable w.r.t. the features and the
  point coordinates, deterministic on the CPU. On the CPU the fused kernel of
  :mod:`spslam.native` computes the same sum (equal to float rounding, tested) in one pass over
  the points, forward and backward, about 4x faster.
- **Growth** (:meth:`Triplane.ensure_covers`) replaces ``features`` by a larger parameter; new
  cells are N(0, init_std^2) from the tri-plane's own seeded CPU generator (its state is part of
  the state dict, so a resumed run grows identically). It returns ``old_to_new`` row indices, so an
  optimiser's state can be carried over.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from . import native

__all__ = ["PLANES", "Triplane"]

PLANES = ((0, 1), (0, 2), (1, 2))
"""World axes (a, b) of the xy, xz and yz planes, in storage order."""


class _PlaneSum(torch.autograd.Function):
    """``f_xy + f_xz + f_yz`` sampled bilinearly (``grid_sample``: zero padding,
    ``align_corners=True``) from the three planes stored as rows of one (R, C) tensor.

    Autograd through slices of ``features`` would build a zero-filled (R, C) gradient per plane
    and add the three; here each plane's gradient is written once into its own rows of one
    buffer (the planes tile the rows). The values are those of the plain autograd graph.
    """

    @staticmethod
    def forward(ctx, features: Tensor, layout: tuple, *grids: Tensor) -> Tensor:
        out: Tensor | None = None
        for (r0, r1, h, w), grid in zip(layout, grids, strict=True):
            f = torch.grid_sampler_2d(_plane_view(features, r0, r1, h, w), grid, 0, 0, True)
            out = f if out is None else out + f  # (1, C, N, 1)
        assert out is not None, "a tri-plane has three planes"
        ctx.save_for_backward(features, *grids)
        ctx.layout = layout
        return out[0, :, :, 0].transpose(0, 1)

    @staticmethod
    def backward(ctx, grad: Tensor):
        features, *grids = ctx.saved_tensors
        need_feat = ctx.needs_input_grad[0]
        g_out = grad.transpose(0, 1).contiguous()[None, :, :, None]  # (1, C, N, 1)
        g_feat = features.new_empty(features.shape) if need_feat else None
        g_grids: list[Tensor | None] = []
        for k, ((r0, r1, h, w), grid) in enumerate(zip(ctx.layout, grids, strict=True)):
            need_grid = ctx.needs_input_grad[2 + k]
            if not (need_feat or need_grid):
                g_grids.append(None)
                continue
            plane = _plane_view(features, r0, r1, h, w)
            g_plane, g_grid = torch.ops.aten.grid_sampler_2d_backward(
                g_out, plane, grid, 0, 0, True, [need_feat, need_grid])
            if g_feat is not None:
                g_feat[r0:r1].view(h, w, -1).copy_(g_plane[0].permute(1, 2, 0))
            g_grids.append(g_grid if need_grid else None)
        return (g_feat, None, *g_grids)


def _plane_view(features: Tensor, r0: int, r1: int, h: int, w: int) -> Tensor:
    """(1, C, h, w) view of the plane stored row-major in rows r0:r1 of features (R, C)."""
    return features[r0:r1].view(1, h, w, features.shape[1]).permute(0, 3, 1, 2)


class Triplane(nn.Module):
    """Three axis-aligned feature planes; see the module docstring for the conventions."""

    # buffers (register_buffer)
    origin: Tensor
    size: Tensor
    rng_state: Tensor

    def __init__(self, cell: float = 0.04, feat_dim: int = 32, init_std: float = 0.01,
                 seed: int = 0, device: torch.device | str = "cpu",
                 dtype: torch.dtype = torch.float32):
        super().__init__()
        self.cell, self.feat_dim, self.init_std = float(cell), int(feat_dim), float(init_std)
        self._gen = torch.Generator().manual_seed(int(seed))
        self.register_buffer("origin", torch.zeros(3, dtype=torch.int64, device=device))
        self.register_buffer("size", torch.zeros(3, dtype=torch.int64, device=device))
        self.register_buffer("rng_state", self._gen.get_state())
        self.features = nn.Parameter(torch.zeros(0, feat_dim, dtype=dtype, device=device))
        self._size_list = [0, 0, 0]  # host copy of ``size``: no device sync per query

    # ----------------------------------------------------------------- layout
    def _sizes(self) -> list[int]:
        return list(self._size_list)

    def _offsets(self, size: list[int]) -> list[int]:
        counts = [size[a] * size[b] for a, b in PLANES]
        return [0, counts[0], counts[0] + counts[1], sum(counts)]

    def plane(self, name: str) -> Tensor:
        """View (size[a], size[b], C) of plane 'xy', 'xz' or 'yz'."""
        k = ("xy", "xz", "yz").index(name)
        a, b = PLANES[k]
        size = self._sizes()
        off = self._offsets(size)
        return self.features[off[k]:off[k + 1]].view(size[a], size[b], self.feat_dim)

    def bounds(self) -> tuple[Tensor, Tensor] | None:
        """World box (bmin (3,), bmax (3,)) covered by the vertices; None while empty."""
        if min(self._size_list) == 0:
            return None
        lo = self.origin.to(self.features.dtype) * self.cell
        return lo, lo + (self.size - 1).to(self.features.dtype) * self.cell

    @property
    def nbytes(self) -> int:
        return self.features.numel() * self.features.element_size()

    # ----------------------------------------------------------------- growth
    def covers(self, bmin: Tensor, bmax: Tensor) -> bool:
        """Whether the box [bmin, bmax] (world, (3,)) lies inside the covered box."""
        box = self.bounds()
        if box is None:
            return False
        lo, hi = box
        return bool((lo <= bmin.to(lo)).all() and (bmax.to(hi) <= hi).all())

    @torch.no_grad()
    def ensure_covers(self, bmin: Tensor, bmax: Tensor) -> Tensor | None:
        """Grow to cover the world box [bmin, bmax] ((3,) each), aligned to the cell grid.

        Returns:
            None when nothing changed, else ``old_to_new`` (R_old,) int64: the new row of each old
            row of ``features``.
        """
        bmin = bmin.detach().reshape(3).cpu().double()
        bmax = bmax.detach().reshape(3).cpu().double()
        if not (torch.isfinite(bmin).all() and torch.isfinite(bmax).all()) or (bmin > bmax).any():
            raise ValueError(f"invalid box {bmin.tolist()} .. {bmax.tolist()}")
        if self.covers(bmin, bmax):
            return None
        lo = torch.floor(bmin / self.cell).long()
        hi = torch.ceil(bmax / self.cell).long()
        old_origin, old_size = self.origin.cpu(), self.size.cpu()
        if int(old_size.min()) > 0:
            lo = torch.minimum(lo, old_origin)
            hi = torch.maximum(hi, old_origin + old_size - 1)
        size = (hi - lo + 1).tolist()
        off = self._offsets(size)
        self._gen.set_state(self.rng_state.cpu())
        new = torch.randn(off[3], self.feat_dim, generator=self._gen, dtype=torch.float64)
        self.rng_state = self._gen.get_state()
        new = (new * self.init_std).to(self.features)
        old_to_new = self._old_rows(old_origin, old_size.tolist(), lo, size, off)
        new[old_to_new] = self.features.detach()
        self.features = nn.Parameter(new, requires_grad=self.features.requires_grad)
        self.origin = lo.to(self.origin.device)
        self.size = torch.tensor(size, dtype=torch.int64, device=self.size.device)
        self._size_list = [int(n) for n in size]
        return old_to_new

    def _old_rows(self, old_origin: Tensor, old_size: list[int], lo: Tensor, size: list[int],
                  off: list[int]) -> Tensor:
        dev = self.features.device
        if min(old_size) == 0:
            return torch.zeros(0, dtype=torch.int64, device=dev)
        shift = (old_origin - lo).tolist()
        parts = []
        for k, (a, b) in enumerate(PLANES):
            i = torch.arange(old_size[a], device=dev) + shift[a]
            j = torch.arange(old_size[b], device=dev) + shift[b]
            parts.append((off[k] + i[:, None] * size[b] + j[None, :]).reshape(-1))
        return torch.cat(parts)

    # ----------------------------------------------------------------- query
    def query(self, points: Tensor) -> Tensor:
        """Summed bilinear features f_xy + f_xz + f_yz.

        Args:
            points: (N, 3) world coordinates.
        Returns:
            (N, C); zero contribution from vertices outside the box (never raises).
        """
        if points.ndim != 2 or points.shape[-1] != 3:
            raise ValueError(f"points must have shape (N, 3), got {tuple(points.shape)}")
        n = points.shape[0]
        if self.features.shape[0] == 0 or n == 0:
            return self.features.new_zeros(n, self.feat_dim)
        if native.usable(self.features, points):
            return native.triplane(self.features, points, self.origin, self.size, self.cell)
        size = self._sizes()
        off = self._offsets(size)
        g = points.to(self.features) / self.cell - self.origin.to(self.features)
        finite = torch.isfinite(g).all(-1, keepdim=True)
        g = torch.where(finite, g, torch.full_like(g, -2.0))
        grids, layout = [], []
        for k, (a, b) in enumerate(PLANES):
            # align_corners=True: vertex i of an axis of n vertices sits at -1 + 2 i / (n - 1)
            x = g[:, b] * (2.0 / max(size[b] - 1, 1)) - 1.0
            y = g[:, a] * (2.0 / max(size[a] - 1, 1)) - 1.0
            grids.append(torch.stack([x, y], dim=-1).view(1, n, 1, 2))
            layout.append((off[k], off[k + 1], size[a], size[b]))
        return _PlaneSum.apply(self.features, tuple(layout), *grids)

    def forward(self, points: Tensor) -> Tensor:
        """Same as :meth:`query`."""
        return self.query(points)

    # ----------------------------------------------------------------- state
    def _load_from_state_dict(self, state_dict, prefix, local_metadata, strict, missing_keys,
                              unexpected_keys, error_msgs):
        """Load planes of any size (the box is data, not architecture)."""
        names = ("features", "origin", "size", "rng_state")
        missing = [prefix + n for n in names if prefix + n not in state_dict]
        if missing:
            missing_keys.extend(missing)
            return
        feats = state_dict[prefix + "features"]
        size = state_dict[prefix + "size"].long().cpu()
        rows = self._offsets(size.tolist())[3]
        if feats.shape != (rows, self.feat_dim):
            error_msgs.append(f"{prefix}features: shape {tuple(feats.shape)} does not match size "
                              f"{size.tolist()} x {self.feat_dim}")
            return
        self.features = nn.Parameter(feats.to(self.features).clone(),
                                     requires_grad=self.features.requires_grad)
        self.origin = state_dict[prefix + "origin"].long().to(self.origin.device).clone()
        self.size = size.to(self.size.device)
        self._size_list = [int(n) for n in size.tolist()]
        self.rng_state = state_dict[prefix + "rng_state"].cpu().clone()
        for key in state_dict:
            if key.startswith(prefix) and key[len(prefix):] not in names:
                unexpected_keys.append(key)
