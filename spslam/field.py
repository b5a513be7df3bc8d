"""The scene field: sparse volume + tri-plane + two shallow decoders -> (tsdf, rgb).

- Geometry: ``t = tanh(F_g([TriLerp(p, V_g), phi(p)]))``, the input being the 8-dim interpolated
  embedding concatenated with the point features ``phi(p)`` of ``decoder.point_input``: none by
  default (:func:`point_features`), so F_g is translation-invariant and the decoder pretrained
  with the point encoder (:mod:`spslam.pretrain`) initialises it. ``t`` in [-1, 1] is the TSDF
  normalised by the truncation tr (metric SDF = t * tr), positive in front of the surface.
- Colour: ``c = sigmoid(F_c(f_xy + f_xz + f_yz))`` in [0, 1].
- Points outside the allocated voxels are invalid: ``t = 1`` (free space), with no gradient; their
  colour is still decoded (the tri-plane covers free space).

All randomness is seeded from ``cfg.seed`` through CPU generators: the same numbers on every
device. ``state_dict()`` holds plain tensors of any size (the volume and planes grow);
``load_state_dict`` accepts them into a freshly built field.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from . import native
from .config import Config, LearningRates
from .encoder import PointEncoder, encode_frame, frame_points, seeded_init_
from .gather import sync_free
from .geometry import pose7_to_matrix
from .keys import search_keys
from .triplane import Triplane
from .volume import (
    CORNER_OFFSETS,
    SparseVolume,
    pack_coords,
    point_voxels,
    unpack_keys,
)

__all__ = ["SceneField", "IntegrateStats", "mlp", "mlp_linears", "point_features",
           "POINT_FEATURES", "geometry_decoder"]

POINT_FEATURES = {"world": 3, "periodic": 6, "none": 0}
"""Width of the point input of the geometry decoder for each ``decoder.point_input``."""


def point_features(points: Tensor, mode: str, voxel_size: float) -> Tensor:
    """The geometry decoder's point input (N, POINT_FEATURES[mode]): the world coordinates
    ('world'), sin and cos of 2 pi x / voxel_size per axis ('periodic'), or nothing ('none')."""
    if mode == "world":
        return points
    if mode == "periodic":
        a = points * (2 * torch.pi / voxel_size)
        return torch.cat([torch.sin(a), torch.cos(a)], dim=-1)
    if mode == "none":
        return points[:, :0]
    raise ValueError(f"decoder.point_input must be one of {sorted(POINT_FEATURES)}, got {mode!r}")


def geometry_decoder(embed_dim: int, hidden: int, layers: int, point_input: str) -> nn.Sequential:
    """The geometry decoder's MLP: [embedding, point features] -> 1 (tanh applied by the caller);
    the pretraining's auxiliary decoder is built by this too, so it can initialise the field's."""
    if point_input not in POINT_FEATURES:
        raise ValueError(f"decoder.point_input must be one of {sorted(POINT_FEATURES)}, got "
                         f"{point_input!r}")
    return mlp(embed_dim + POINT_FEATURES[point_input], hidden, layers, 1)


def mlp_linears(seq: nn.Module) -> list[nn.Linear] | None:
    """The Linear layers of a :func:`mlp` stack (Linear, ReLU, ..., Linear), else None."""
    mods = list(seq.children()) if isinstance(seq, nn.Sequential) else []
    if not mods or len(mods) % 2 != 1:
        return None
    linears = [m for m in mods[::2] if isinstance(m, nn.Linear) and m.bias is not None]
    if len(linears) != len(mods[::2]) or not all(isinstance(m, nn.ReLU) for m in mods[1::2]):
        return None
    return linears


def mlp(n_in: int, hidden: int, layers: int, n_out: int) -> nn.Sequential:
    """``layers`` hidden Linear+ReLU layers of width ``hidden``, then a Linear to ``n_out``."""
    mods: list[nn.Module] = []
    for k in range(layers):
        mods += [nn.Linear(n_in if k == 0 else hidden, hidden), nn.ReLU()]
    mods.append(nn.Linear(hidden if layers else n_in, n_out))
    return nn.Sequential(*mods)


@dataclass
class IntegrateStats:
    """What one :meth:`SceneField.integrate` call changed."""
    points: int
    """The frame's points (finite, with a normal). With fusion off only those in voxels with a
    missing corner are encoded: the codes of allocated corners would be discarded."""
    corners_encoded: int
    """Distinct corners the frame's points reached."""
    corners_new: int
    """Corners appended to the volume (encoded plus dilation); volume rows before stay put."""
    plane_remap: Tensor | None
    """``old_to_new`` rows of the tri-plane features when the planes grew, else None."""


class SceneField(nn.Module):
    """V_g + Omega + F_g + F_c.

    ``forward(points (N, 3)) -> (tsdf (N,), rgb (N, 3), valid (N,))``.
    """

    def __init__(self, cfg: Config, device: torch.device | str | None = None,
                 dtype: torch.dtype = torch.float32):
        super().__init__()
        self.cfg = cfg
        device = torch.device(cfg.device if device is None else device)
        v, tp, dec = cfg.volume, cfg.triplane, cfg.decoder
        self.volume = SparseVolume(v.voxel_size, v.embed_dim, device, dtype)
        self.triplane = Triplane(tp.cell, tp.feat_dim, tp.init_std, cfg.seed + 2, device, dtype)
        self.point_input = dec.point_input
        self.geo_decoder = seeded_init_(geometry_decoder(v.embed_dim, dec.hidden, dec.layers,
                                                         dec.point_input), cfg.seed)
        self.color_decoder = seeded_init_(mlp(tp.feat_dim, dec.hidden, dec.layers, 3), cfg.seed + 1)
        self.geo_decoder.to(device, dtype)
        self.color_decoder.to(device, dtype)

    def forward(self, points: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Decode points.

        Args:
            points: (N, 3) world coordinates.
        Returns:
            tsdf (N,) normalised in [-1, 1] (1 where invalid), rgb (N, 3) in [0, 1],
            valid (N,) bool: inside allocated voxels.
        """
        tsdf, valid = self.geometry(points)
        return tsdf, self.color(points), valid

    def geometry(self, points: Tensor) -> tuple[Tensor, Tensor]:
        """Normalised TSDF (N,) (1, without gradient, outside allocated voxels) and valid (N,).

        The decoder runs only on the valid points (on every point, without a host sync, where
        :func:`spslam.gather.sync_free`: the same values)."""
        if points.ndim != 2 or points.shape[-1] != 3:
            raise ValueError(f"points must have shape (N, 3), got {tuple(points.shape)}")
        if sync_free(points):
            emb, valid = self.volume.query_dense(points)
            safe = torch.where(valid[:, None], points, torch.zeros_like(points)).to(emb)
            x = torch.cat([emb, point_features(safe, self.point_input, self.volume.voxel_size)], -1)
            t = torch.tanh(self.geo_decoder(x)[:, 0])
            return torch.where(valid, t, torch.ones_like(t)), valid
        emb, idx, valid = self.volume.query_valid(points)
        p = point_features(points.to(emb).index_select(0, idx), self.point_input,
                           self.volume.voxel_size)
        x = torch.cat([emb, p], dim=-1)
        t = torch.tanh(self.geo_decoder(x)[:, 0])
        tsdf = torch.ones(points.shape[0], dtype=emb.dtype, device=emb.device)
        return tsdf.index_put((idx,), t), valid

    def color(self, points: Tensor) -> Tensor:
        """RGB (N, 3) in [0, 1] decoded from the summed tri-plane features."""
        if points.ndim != 2 or points.shape[-1] != 3:
            raise ValueError(f"points must have shape (N, 3), got {tuple(points.shape)}")
        return torch.sigmoid(self.color_decoder(self.triplane.query(points)))

    @torch.no_grad()
    def integrate(self, depth: Tensor, K: Tensor, T: Tensor, encoder: PointEncoder,
                  cfg: Config | None = None, generator: torch.Generator | None = None
                  ) -> IntegrateStats:
        """Encode a depth frame and fuse it into the volume; grow the tri-plane to cover it.

        The encoder sees :func:`spslam.encoder.frame_points` (valid pixels, normals of radius
        ``cfg.encoder.normal_radius_px``, every ``pixel_stride``-th pixel) in the world frame; the
        codes are fused (``cfg.volume.fusion``), the dilation band (``band_voxels``) allocated and
        the planes grown (with ``cfg.triplane.grow_margin``) when the band leaves their box. With
        ``cfg.encoder.init == 'normal'`` nothing is encoded: every newly allocated corner gets a
        N(0, init_std) embedding drawn from ``generator``.

        Args:
            depth: (H, W) metres; K: (3, 3); T: camera-to-world (4, 4) or (7,).
            cfg: defaults to the field's config.
            generator: CPU generator of the 'normal' init.
        """
        cfg = self.cfg if cfg is None else cfg
        dev = self.volume.keys.device
        v, e = cfg.volume, cfg.encoder
        p_w, n_w = frame_points(depth.to(dev), K, T, v.min_depth, v.max_depth,
                                e.normal_radius_px, e.pixel_stride)
        vol = self.volume
        if v.band_init == "projective":
            vol.push_mark(v.band_init_window)
        base, _, finite = point_voxels(p_w, v.voxel_size)
        finite &= torch.isfinite(n_w).all(-1)
        if not bool(finite.all()):  # frame_points keeps valid pixels: all finite as a rule
            p_w, n_w, base = p_w[finite], n_w[finite], base[finite]
        if p_w.shape[0] == 0:
            return IntegrateStats(0, 0, 0, None)
        # The frame's voxels and their corners, and which corners have no band yet (missing, or
        # allocated only as another corner's band). Only those need dilating: the result is the
        # same as dilating all of them.
        vox, vinv = torch.unique(pack_coords(base), return_inverse=True)
        ijk = unpack_keys(vox)
        uniq = native.voxel_corners(vox)  # the voxels' corners, sorted and unique
        if uniq is None:
            uniq = torch.unique(pack_coords(ijk[:, None, :] + CORNER_OFFSETS.to(dev)))
        rows, found = vol.lookup(uniq)
        fresh = ~found | ~vol.banded[rows] if vol.num_corners else ~found
        n_new, n_enc = 0, int(uniq.numel())
        if e.init != "normal":
            if not v.fusion:
                # insert-only: the codes of allocated corners are discarded, so only the points
                # of voxels with a missing corner are encoded (every point pooled into a missing
                # corner lies in such a voxel, so the new corners' codes are unchanged)
                corners = pack_coords(ijk[:, None, :] + CORNER_OFFSETS.to(dev))  # (V, 8)
                missing = ~found[search_keys(uniq, corners)]
                sel = missing.any(dim=1)[vinv]
                p_w, n_w = p_w[sel], n_w[sel]
            keys, codes, weights = encode_frame(p_w, n_w, v.voxel_size, encoder,
                                                e.full_weight_points)
            n_new = vol.fuse(keys, codes, weights, fusion=v.fusion, mode=v.fusion_mode)
        std = e.init_std if e.init == "normal" else 0.0
        band = uniq[fresh]
        n_new += vol.allocate_band(band, v.band_voxels, std, generator)
        vol.banded[vol.lookup(band)[0]] = True
        if v.band_init == "projective" and e.init != "normal":
            self._settle_band(depth.to(dev), K, T, keys, codes, cfg)
        # the planes cover the band of every corner the frame reached (a cube of band_voxels
        # around each): the box of the frame's voxels, widened by the band
        bmin = (ijk.min(0).values - v.band_voxels).to(torch.float64) * v.voxel_size
        bmax = (ijk.max(0).values + 1 + v.band_voxels).to(torch.float64) * v.voxel_size
        remap = None
        if not self.triplane.covers(bmin, bmax):
            m = cfg.triplane.grow_margin
            remap = self.triplane.ensure_covers(bmin - m, bmax + m)
        return IntegrateStats(int(finite.sum()), n_enc, n_new, remap)

    @torch.no_grad()
    def _settle_band(self, depth: Tensor, K: Tensor, T: Tensor, keys: Tensor, codes: Tensor,
                     cfg: Config) -> None:
        """Give the band corners not yet settled that this frame sees in front of its surface
        (or within tr behind it) the code, among ``codes`` (this frame's encoded corners, at
        ``keys``; with fewer than 256 of them also the encoded codes of the window's rows), whose
        decoded TSDF is nearest the corner's projective TSDF ``(D - z) / tr``. Only rows
        appended within the last ``band_init_window`` integrations are checked."""
        vol, v = self.volume, cfg.volume
        start = int(vol.marks[0]) if vol.marks.numel() else 0
        rows = start + torch.nonzero(~vol.settled[start:]).squeeze(1)
        if rows.numel() == 0:
            return
        if codes.shape[0] < 256:  # few fresh codes (a view inside the band): the window's too
            enc = start + torch.nonzero(vol.weights[start:] > 0).squeeze(1)
            keys = torch.cat([keys.to(vol.keys), vol.keys.index_select(0, enc)])
            codes = torch.cat([codes.to(vol.prior), vol.prior.index_select(0, enc)])
            if codes.shape[0] == 0:
                return
        Tm = (pose7_to_matrix(T) if T.shape == (7,) else T).to(rows.device, torch.float64)
        Kd = K.to(rows.device, torch.float64)
        p = unpack_keys(vol.keys.index_select(0, rows)).to(torch.float64) * v.voxel_size
        pc = (p - Tm[:3, 3]) @ Tm[:3, :3]  # world to camera
        z = pc[:, 2]
        zs = z.clamp_min(1e-9)
        u = torch.round(Kd[0, 0] * pc[:, 0] / zs + Kd[0, 2])
        r = torch.round(Kd[1, 1] * pc[:, 1] / zs + Kd[1, 2])
        h, w = depth.shape
        inside = (z > v.min_depth) & (u >= 0) & (u < w) & (r >= 0) & (r < h)
        ui = torch.where(inside, u, torch.zeros_like(u)).long()
        ri = torch.where(inside, r, torch.zeros_like(r)).long()
        d = depth[ri, ui].to(torch.float64)
        seen = inside & torch.isfinite(d) & (d > v.min_depth) & (d <= v.max_depth)
        seen &= z <= d + v.truncation  # far behind the surface: occluded, not seen
        codes = codes.to(vol.embeddings)
        target = ((d - z) / v.truncation).clamp(-1.0, 1.0)[seen].to(codes.dtype)
        rows = rows[seen]
        if rows.numel() == 0:
            return
        pts = unpack_keys(keys.to(rows.device)).to(codes.dtype) * v.voxel_size
        x = torch.cat([codes, point_features(pts, self.point_input, v.voxel_size)], dim=-1)
        decoded, order = torch.sort(torch.tanh(self.geo_decoder(x)[:, 0]))
        n = decoded.numel()
        hi = torch.searchsorted(decoded, target.contiguous()).clamp_max(n - 1)
        lo = (hi - 1).clamp_min(0)
        pick = torch.where((target - decoded[lo]).abs() <= (decoded[hi] - target).abs(), lo, hi)
        emb = codes[order[pick]].to(vol.embeddings)
        vol.embeddings.data[rows] = emb
        vol.prior[rows] = emb
        vol.settled[rows] = True

    def render_tables(self) -> native.RenderTables | None:
        """The field, frozen, in the layout of the fused renderer
        (:func:`spslam.native.render_loss`), or None where it does not apply: the C kernels not
        usable (:func:`spslam.native.usable`), a sync-free device, a point input to the geometry
        decoder, decoders other than :func:`mlp` stacks of one depth and width (at most 8
        layers), or an empty volume or tri-plane. Valid until the field next changes."""
        emb, feat = self.volume.embeddings, self.triplane.features
        if not native.usable(emb, feat) or sync_free(emb) or self.point_input != "none":
            return None
        geo, col = mlp_linears(self.geo_decoder), mlp_linears(self.color_decoder)
        if geo is None or col is None or len(geo) != len(col) or len(geo) > 9:
            return None
        hidden = geo[0].out_features if len(geo) > 1 else 0
        if any(lin.out_features != hidden for lin in geo[:-1] + col[:-1]):
            return None
        vox = self.volume._voxel_index()
        if len(vox) == 0 or feat.shape[0] == 0:
            return None
        blocks, block_rows, slots = vox.search_tables()
        return native.RenderTables(
            emb.detach().contiguous(), vox.rows.contiguous(), blocks.contiguous(),
            block_rows.contiguous(), slots.contiguous(), float(self.volume.voxel_size),
            native.pack_mlp(geo, emb.dtype), native.pack_mlp(col, emb.dtype),
            native.pack_mlp(geo, emb.dtype, True), native.pack_mlp(col, emb.dtype, True),
            len(geo) - 1, hidden, feat.detach().contiguous(),
            self.triplane.origin.cpu().long().contiguous(),
            self.triplane.size.cpu().long().contiguous(), float(self.triplane.cell))

    def param_groups(self, lr: LearningRates | None = None) -> list[dict]:
        """Optimiser parameter groups: embeddings, planes, decoders, with the learning rates
        ``lr`` (default: mapping's). The volume and plane parameters are replaced when they grow:
        rebuild the optimiser (or swap the tensors in its groups) after an :meth:`integrate` that
        grew them."""
        lr = self.cfg.mapping.lr if lr is None else lr
        decoders = list(self.geo_decoder.parameters()) + list(self.color_decoder.parameters())
        return [
            {"name": "embeddings", "params": [self.volume.embeddings], "lr": lr.embed},
            {"name": "planes", "params": [self.triplane.features], "lr": lr.plane},
            {"name": "decoders", "params": decoders, "lr": lr.decoder},
        ]

    @property
    def nbytes(self) -> int:
        """Bytes of the scene model: volume, planes and decoders."""
        dec = sum(p.numel() * p.element_size() for p in
                  list(self.geo_decoder.parameters()) + list(self.color_decoder.parameters()))
        return self.volume.nbytes + self.triplane.nbytes + dec

