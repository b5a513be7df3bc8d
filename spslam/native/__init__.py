"""Fused CPU kernels for the scene field's two lookups: the sparse volume's trilinear
interpolation and the tri-plane's bilinear sum, forward and backward.

Each lookup is a few dozen small torch operations on the CPU (voxel search, corner rows,
weights, gather, weighted sum, and as many again backward); in C it is one pass over the points.
The kernels (``kernels.c``) are compiled on first use with the system C compiler (``$CC``, else
``cc``) into a cache folder (``$SPSLAM_NATIVE_DIR``, else ``~/.cache/spslam``; a file per source
hash, written atomically, so concurrent processes share it) and loaded with ctypes. Without a
compiler the callers fall back to their torch code with one warning: the results agree to float
rounding (tested), not bit for bit.

**Where they apply:** CPU tensors of float32 or float64 (:func:`usable`); CUDA tensors always
take the torch code. ``SPSLAM_NATIVE=0`` or :func:`set_enabled` turns them off.

**Determinism:** the work is split over ``torch.get_num_threads()`` Python threads (ctypes
releases the GIL) by points for the forward pass and the points' gradients, and by channels for
the tables' gradients, so every sum is taken in the same order whatever the split: the same
inputs give the same bits.
"""

from __future__ import annotations

import contextlib
import ctypes
import hashlib
import os
import platform
import subprocess
import tempfile
import threading
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import torch
from torch import Tensor

from ..threads import GrowingPool

__all__ = ["available", "usable", "set_enabled", "use", "voxel_find", "trilerp", "triplane",
           "render_loss", "render_grads", "FieldGrads", "RenderTables", "pack_mlp", "unpack_mlp",
           "dilate_missing", "merge_sorted", "search_sorted", "voxel_corners"]

_SOURCE = Path(__file__).with_name("kernels.c")
_INCLUDES = (Path(__file__).with_name("render.inc"),)
"""Files ``kernels.c`` includes: part of the source the build cache is keyed by."""
_FLAGS = ["-O3", "-fPIC", "-shared", "-fno-strict-aliasing"]
_lock = threading.Lock()
_state: dict = {"lib": None, "tried": False, "enabled": os.environ.get("SPSLAM_NATIVE", "1") != "0"}
_pool = GrowingPool("spslam-native")
_MIN_SPLIT = 4096  # points below which one thread does the work


def _cache_dir() -> Path:
    env = os.environ.get("SPSLAM_NATIVE_DIR")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "spslam"


def source_bytes() -> bytes:
    """The kernels' source: ``kernels.c`` and the files it includes."""
    return b"".join(f.read_bytes() for f in (_SOURCE, *_INCLUDES))


def _build(src: bytes) -> Path:
    cc = os.environ.get("CC", "cc")
    tag = hashlib.sha256(src + " ".join([cc, *_FLAGS, platform.machine()]).encode()).hexdigest()
    folder = _cache_dir()
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:
        folder = Path(tempfile.gettempdir()) / "spslam-native"
        folder.mkdir(parents=True, exist_ok=True)
    lib = folder / f"kernels-{tag[:16]}.so"
    if lib.is_file():
        return lib
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=folder)
    os.close(fd)
    try:
        try:
            subprocess.run([cc, *_FLAGS, "-o", tmp, str(_SOURCE), "-lm"], check=True,
                           capture_output=True, timeout=120)
        except subprocess.CalledProcessError:  # no x86-64-v3 clones here: one baseline build
            subprocess.run([cc, *_FLAGS, "-DSPSLAM_NO_CLONES", "-o", tmp, str(_SOURCE), "-lm"],
                           check=True, capture_output=True, timeout=120)
        os.replace(tmp, lib)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return lib


def _load():
    with _lock:
        if not _state["tried"]:
            _state["tried"] = True
            try:
                _state["lib"] = _declare(ctypes.CDLL(str(_build(source_bytes()))))
            except (OSError, subprocess.SubprocessError) as e:
                warnings.warn(f"spslam.native: the C kernels are unavailable ({e}); using the "
                              f"torch code", RuntimeWarning, stacklevel=3)
    return _state["lib"]


def _declare(lib):
    P, N, D = ctypes.c_void_p, ctypes.c_int64, ctypes.c_double  # pointer, int64, double
    sig = {
        "voxel_find": [P, N, N, D, P, P, N, P, P],
        # table, d, aux0, aux1, scale, points, lo, hi, out
        "trilerp_fwd": [P, N, P, P, D, P, N, N, P],
        "triplane_fwd": [P, N, P, P, D, P, N, N, P],
        # table, d, aux0, aux1, scale, points, lo, hi, grad, g_points
        "trilerp_bwd_pts": [P, N, P, P, D, P, N, N, P, P],
        "triplane_bwd_pts": [P, N, P, P, D, P, N, N, P, P],
        # d, aux0, aux1, scale, points, n, grad, k0, k1, g_table, idx (NULL: all points)
        "trilerp_bwd_table": [N, P, P, D, P, N, P, N, N, P, P],
        "triplane_bwd_table": [N, P, P, D, P, N, P, N, N, P, P],
        # origins, dirs, z, depth, rgb, samples, table, dim, vox_rows, blocks, block_rows,
        # nblocks, slots, voxel_size, geo and colour weights, both transposed, layers, hidden,
        # features, channels, origin, size, cell, params, lo, hi, loss, g_origins, g_dirs,
        # seconds, points, vpos, kept, g_emb, g_feat, g_dec, chunk
        "render_loss": [P, P, P, P, P, N, P, N, P, P, P, N, P, D, P, P, P, P, N, N, P, N, P, P,
                        D, P, N, N, P, P, P, P, P, P, P, P, P, P, N],
    }
    for name, args in sig.items():
        for s in ("f", "d"):
            fn = getattr(lib, f"{name}_{s}")
            fn.argtypes, fn.restype = args, None
    # key sets (no scalar type): in, n, lo, hi, shift bits, out; in, n, sorted, m, out
    for name, args in (("keys_dilate_axis", [P, N, N, N, N, P]),
                       ("keys_missing", [P, N, P, N, P])):
        fn = getattr(lib, name)
        fn.argtypes, fn.restype = args, N
    lib.keys_merge.argtypes, lib.keys_merge.restype = [P, P, N, P, P, N, P, P], None
    lib.keys_search.argtypes, lib.keys_search.restype = [P, N, P, N, P], None
    return lib


def available() -> bool:
    """Whether the kernels are compiled and loaded (compiles them on the first call)."""
    return _load() is not None


def set_enabled(flag: bool) -> bool:
    """Turn the kernels on or off for this process; returns the previous setting."""
    old, _state["enabled"] = _state["enabled"], bool(flag)
    return old


@contextlib.contextmanager
def use(flag: bool):
    """Inside the block the kernels are on (``True``) or off; the setting is restored after."""
    old = set_enabled(flag)
    try:
        yield
    finally:
        set_enabled(old)


def usable(*tensors: Tensor) -> bool:
    """Whether the kernels apply: enabled, available, and every tensor a CPU float32 or float64
    tensor of one dtype."""
    if not _state["enabled"]:
        return False
    dt = tensors[0].dtype
    if dt not in (torch.float32, torch.float64):
        return False
    if any(t.device.type != "cpu" or t.dtype != dt for t in tensors):
        return False
    return available()


def _fn(name: str, dtype: torch.dtype):
    return getattr(_load(), f"{name}_{'f' if dtype == torch.float32 else 'd'}")


def _ptr(t: Tensor) -> int:
    return t.data_ptr()


def _split(n: int, call, grain: int = _MIN_SPLIT) -> None:
    """``call(lo, hi)`` over [0, n) in one range per thread (ranges of at least ``grain``)."""
    k = max(1, min(torch.get_num_threads(), n // max(grain, 1)))
    if k == 1:
        call(0, n)
        return
    pool = _pool.get(k)
    bounds = [n * i // k for i in range(k + 1)]
    for f in [pool.submit(call, bounds[i], bounds[i + 1]) for i in range(k)]:
        f.result()


# ----------------------------------------------------------------------------- voxel search
def voxel_find(points: Tensor, voxel_size: float, blocks: Tensor, block_rows: Tensor,
               slots: Tensor) -> Tensor:
    """Position (N,) int64 in a :class:`spslam.voxel_index.VoxelIndex` of each point's voxel,
    -1 where it is not complete or the point is not finite (the index's sorted block keys, their
    rows and the int32 slot table)."""
    pts = points.detach().contiguous()
    out = torch.empty(pts.shape[0], dtype=torch.int64)
    blocks, block_rows, slots = blocks.contiguous(), block_rows.contiguous(), slots.contiguous()
    fn = _fn("voxel_find", pts.dtype)
    _split(pts.shape[0], lambda lo, hi: fn(_ptr(pts), lo, hi, float(voxel_size), _ptr(blocks),
                                           _ptr(block_rows), blocks.numel(), _ptr(slots),
                                           _ptr(out)))
    return out


# ----------------------------------------------------------------------------- key sets
def _dilate(keys: Tensor, lo: int, hi: int) -> Tensor | None:
    """The sorted unique keys ``key + (a, b, c)`` for every offset with each of a, b, c in
    ``[lo, hi]``, of ``keys`` (sorted, unique, CPU int64): one merge per axis. None where the
    kernels are off or not compiled, or a shift leaves the packed key range."""
    if not _state["enabled"] or not 1 <= hi - lo + 1 <= 64 or keys.device.type != "cpu" \
            or keys.dtype != torch.int64:
        return None
    lib = _load()
    if lib is None:
        return None
    cur = keys.contiguous()
    for bits in (0, 21, 42):  # k, j, i (spslam.keys: k in the lowest 21 bits)
        if (lo, hi) == (0, 0) or cur.numel() == 0:
            break
        out = torch.empty(cur.numel() * (hi - lo + 1), dtype=torch.int64)
        n = lib.keys_dilate_axis(_ptr(cur), cur.numel(), lo, hi, bits, _ptr(out))
        if n < 0:
            return None
        cur = out[:n]
    return cur


def voxel_corners(voxels: Tensor) -> Tensor | None:
    """The sorted unique keys of the 8 corners of the voxels ``voxels`` (sorted unique keys of
    their lowest corners): ``unique(pack_coords(ijk + CORNER_OFFSETS))`` without a sort. None
    where the kernels do not apply."""
    return _dilate(voxels, 0, 1)


def dilate_missing(keys: Tensor, radius: int, existing: Tensor) -> Tensor | None:
    """The sorted keys of all corners within ``radius`` (per axis, a cube) of ``keys`` (sorted,
    unique, int64) that are not in ``existing`` (sorted int64): what
    ``dilate_keys(keys, radius)`` minus ``existing`` gives (:mod:`spslam.volume`), in one
    sorted merge per axis instead of three sorts of all the shifted copies. None where the
    kernels do not apply (off, not compiled, not CPU int64 tensors) or a corner lies within
    ``radius`` of the key range's edge: the caller's torch code then runs (and raises there)."""
    if radius < 0:
        return None
    cur = _dilate(keys, -radius, radius)
    if cur is None or existing.device.type != "cpu" or existing.dtype != torch.int64:
        return None
    lib = _load()
    existing = existing.contiguous()
    out = torch.empty(cur.numel(), dtype=torch.int64)
    n = lib.keys_missing(_ptr(cur), cur.numel(), _ptr(existing), existing.numel(), _ptr(out))
    return out[:n].clone()


def search_sorted(sorted_keys: Tensor, queries: Tensor) -> Tensor | None:
    """``torch.searchsorted(sorted_keys, queries)`` (the leftmost positions, int64, the queries'
    shape) of int64 ``queries`` in the sorted int64 ``sorted_keys``, walking the keys once where
    the queries are ascending (the volume's lookups: sorted key sets) instead of bisecting all of
    them for each. None where the kernels do not apply (the caller's torch code runs)."""
    if not _state["enabled"] or any(t.device.type != "cpu" or t.dtype != torch.int64
                                    for t in (sorted_keys, queries)) or sorted_keys.ndim != 1:
        return None
    lib = _load()
    if lib is None:
        return None
    sk, q = sorted_keys.contiguous(), queries.contiguous()
    out = torch.empty(q.shape, dtype=torch.int64)
    lib.keys_search(_ptr(sk), sk.numel(), _ptr(q), q.numel(), _ptr(out))
    return out


def merge_sorted(keys: Tensor, rows: Tensor, add: Tensor, first_row: int
                 ) -> tuple[Tensor, Tensor] | None:
    """The sorted keys and their rows after appending ``add`` (unique keys, none in ``keys``,
    given rows ``first_row, first_row + 1, ...``) to a table indexed by ``keys`` (sorted) and
    ``rows``: what sorting all keys again gives (keys are unique, so the order is), in one
    merge. None where the kernels do not apply (the caller sorts)."""
    if not _state["enabled"] or any(t.device.type != "cpu" or t.dtype != torch.int64
                                    for t in (keys, rows, add)):
        return None
    lib = _load()
    if lib is None:
        return None
    order = torch.argsort(add)  # appended rows keep their given order; the index sorts them
    add_sorted = add.index_select(0, order).contiguous()
    add_rows = (order + int(first_row)).contiguous()
    keys, rows = keys.contiguous(), rows.contiguous()
    m, n = keys.numel(), add.numel()
    out_k = torch.empty(m + n, dtype=torch.int64)
    out_r = torch.empty(m + n, dtype=torch.int64)
    lib.keys_merge(_ptr(keys), _ptr(rows), m, _ptr(add_sorted), _ptr(add_rows), n, _ptr(out_k),
                   _ptr(out_r))
    return out_k, out_r


# ----------------------------------------------------------------------------- lookups
class _Lookup(torch.autograd.Function):
    """A weighted sum of table rows at points: ``kind`` names the kernels (``trilerp`` or
    ``triplane``), ``aux0``, ``aux1`` and ``scale`` are their layout arguments (voxel corner rows,
    voxel positions and voxel size; or plane origin, size and cell)."""

    @staticmethod
    def forward(ctx, kind: str, table: Tensor, points: Tensor, aux0: Tensor, aux1: Tensor,
                scale: float) -> Tensor:
        n, d = points.shape[0], table.shape[1]
        out = table.new_empty(n, d)
        fn = _fn(f"{kind}_fwd", table.dtype)
        _split(n, lambda lo, hi: fn(_ptr(table), d, _ptr(aux0), _ptr(aux1), scale, _ptr(points),
                                    lo, hi, _ptr(out)))
        ctx.save_for_backward(table, points, aux0, aux1)
        ctx.kind, ctx.scale = kind, scale
        return out

    @staticmethod
    def backward(ctx, grad: Tensor):
        table, points, aux0, aux1 = ctx.saved_tensors
        kind, scale = ctx.kind, ctx.scale
        grad = grad.contiguous().to(table.dtype)
        n, d = points.shape[0], table.shape[1]
        g_table = g_pts = None
        if ctx.needs_input_grad[1]:
            g_table = _table_grad(kind, table, aux0, aux1, scale, points, grad)
        if ctx.needs_input_grad[2]:
            g_pts = torch.empty_like(points)
            fn = _fn(f"{kind}_bwd_pts", table.dtype)
            _split(n, lambda lo, hi: fn(_ptr(table), d, _ptr(aux0), _ptr(aux1), scale,
                                        _ptr(points), lo, hi, _ptr(grad), _ptr(g_pts)))
        return None, g_table, g_pts, None, None, None


def _table_grad(kind: str, table: Tensor, aux0: Tensor, aux1: Tensor, scale: float,
                points: Tensor, grad: Tensor, split: bool = True, idx: Tensor | None = None
                ) -> Tensor:
    """The gradient of a lookup's table from that of its output ``grad`` (M, D) at ``points``
    (split by channels over the threads unless ``split`` is False: each row's sum runs in point
    order either way). With ``idx`` (int64, ascending), only the points ``idx`` of ``points``,
    ``grad`` (and of the per-point ``aux1``, the volume's voxel positions) count: the same bits as
    passing those rows, without copying them."""
    g_table = torch.zeros_like(table)
    n, d = (points.shape[0] if idx is None else idx.numel()), table.shape[1]
    if n == 0:
        return g_table
    fn = _fn(f"{kind}_bwd_table", table.dtype)
    rows = None if idx is None else _ptr(idx)

    def call(k0: int, k1: int) -> None:
        fn(d, _ptr(aux0), _ptr(aux1), scale, _ptr(points), n, _ptr(grad), k0, k1, _ptr(g_table),
           rows)

    if split:
        _split(d, call, grain=1)
    else:
        call(0, d)
    return g_table


def trilerp(table: Tensor, points: Tensor, vox_rows: Tensor, vpos: Tensor,
            voxel_size: float) -> Tensor:
    """Trilinear interpolation (M, D) of corner values ``table`` (K, D) at ``points`` (M, 3),
    each inside the complete voxel ``vpos`` (M,) whose corner rows are ``vox_rows[vpos]``
    ((V, 8) int64, :data:`spslam.keys.CORNER_OFFSETS` order). Differentiable w.r.t. the table
    and the points."""
    return _Lookup.apply("trilerp", table.contiguous(),
                         points.to(table.dtype).contiguous(), vox_rows.contiguous(),
                         vpos.contiguous(), float(voxel_size))


def triplane(features: Tensor, points: Tensor, origin: Tensor, size: Tensor,
             cell: float) -> Tensor:
    """Summed bilinear features (N, C) of the planes stored in ``features`` (R, C) (the
    :class:`spslam.triplane.Triplane` layout: origin and size (3,) int64) at ``points`` (N, 3);
    vertices outside the box contribute zero. Differentiable w.r.t. the features and points."""
    return _Lookup.apply("triplane", features.contiguous(),
                         points.to(features.dtype).contiguous(),
                         origin.detach().cpu().long().contiguous(),
                         size.detach().cpu().long().contiguous(), float(cell))


# ----------------------------------------------------------------------------- renderer
@dataclass(frozen=True)
class RenderTables:
    """The constants of :func:`render_loss`: the scene field, frozen, in the kernel's layout
    (built by :meth:`spslam.field.SceneField.render_tables`). One dtype, CPU, contiguous."""

    embeddings: Tensor
    """(K, E) corner embeddings."""
    vox_rows: Tensor
    """(V, 8) int64 corner rows of the complete voxels."""
    blocks: Tensor
    """The voxel index's sorted block keys, their rows and the int32 slot table
    (:class:`spslam.voxel_index.VoxelIndex`)."""
    block_rows: Tensor
    slots: Tensor
    voxel_size: float
    geo: Tensor
    """The geometry decoder's weights packed by :func:`pack_mlp` (input E, output 1)."""
    color: Tensor
    """The colour decoder's, packed (input C, output 3)."""
    geo_t: Tensor
    """Both again with every weight matrix transposed (``pack_mlp(..., transposed=True)``)."""
    color_t: Tensor
    layers: int
    """Hidden layers of each decoder (the same for both)."""
    hidden: int
    features: Tensor
    """(R, C) tri-plane features; ``origin`` and ``size`` (3,) int64 its box."""
    origin: Tensor
    size: Tensor
    cell: float


def pack_mlp(linears: Sequence[torch.nn.Linear], dtype: torch.dtype,
             transposed: bool = False) -> Tensor:
    """The weights and biases of a Linear stack, layer by layer (W, or W transposed, row-major,
    then b)."""
    parts = []
    for lin in linears:
        w = lin.weight.detach()
        parts += [(w.t() if transposed else w).reshape(-1), lin.bias.detach().reshape(-1)]
    return torch.cat(parts).to(dtype).contiguous()


_scratch_buffers = threading.local()


def _scratch(name: str, shape: tuple, dtype: torch.dtype) -> Tensor:
    """A buffer of this thread's, reused by the next call of the same shape and dtype (the
    mapping outputs are a few MB per iteration: fresh ones would be zeroed by the system page
    by page every time). Its content is whatever the last call left."""
    pool = getattr(_scratch_buffers, "pool", None)
    if pool is None:
        pool = _scratch_buffers.pool = {}
    buf = pool.get(name)
    if buf is None or buf.shape != shape or buf.dtype != dtype:
        buf = pool[name] = torch.empty(shape, dtype=dtype)
    return buf


def _render(tab: RenderTables, origins: Tensor, dirs: Tensor, z: Tensor, depth: Tensor,
            rgb: Tensor, params: tuple, grads: bool, field_grads: bool = False) -> dict:
    """Call the kernel over the rays (split over threads; at blocks of ``_RAY_GRAIN`` rays with
    ``field_grads``). Returns the per-ray losses, the rays' gradients (``grads``), the mapping
    outputs (``field_grads``, see render.inc) and the forward / backward CPU seconds."""
    n, s = z.shape
    dt = tab.embeddings.dtype
    e, c = tab.embeddings.shape[1], tab.features.shape[1]
    o, d = origins.detach().to(dt).contiguous(), dirs.detach().to(dt).contiguous()
    zz, dd = z.detach().to(dt).contiguous(), depth.detach().to(dt).contiguous()
    cc = rgb.detach().to(dt).contiguous()
    prm = torch.tensor([*params, 1.0 / max(n, 1)], dtype=torch.float64)
    out: dict = {"loss": torch.empty(n, dtype=dt)}
    if grads or field_grads:
        out["g_origins"], out["g_dirs"] = torch.empty(n, 3, dtype=dt), torch.empty(n, 3, dtype=dt)
    blocks = -(-n // _RAY_GRAIN)
    if field_grads:
        out.update(points=_scratch("points", (n * s, 3), dt),
                   vpos=_scratch("vpos", (n * s,), torch.int64),
                   kept=_scratch("kept", (n * s,), torch.int8),
                   g_emb=_scratch("g_emb", (n * s, e), dt),
                   g_feat=_scratch("g_feat", (n * s, c), dt),
                   g_dec=torch.zeros(blocks, tab.geo.numel() + tab.color.numel(), dtype=dt))
    fn = _fn("render_loss", dt)
    seconds: list[Tensor] = []

    def opt(name: str):
        return _ptr(out[name]) if name in out else None

    def call(lo: int, hi: int) -> None:
        sec = torch.zeros(2, dtype=torch.float64)
        fn(_ptr(o), _ptr(d), _ptr(zz), _ptr(dd), _ptr(cc), s, _ptr(tab.embeddings), e,
           _ptr(tab.vox_rows), _ptr(tab.blocks), _ptr(tab.block_rows), tab.blocks.numel(),
           _ptr(tab.slots), tab.voxel_size, _ptr(tab.geo), _ptr(tab.color),
           _ptr(tab.geo_t), _ptr(tab.color_t), tab.layers, tab.hidden,
           _ptr(tab.features), c, _ptr(tab.origin), _ptr(tab.size), tab.cell,
           _ptr(prm), lo, hi, _ptr(out["loss"]), opt("g_origins"), opt("g_dirs"), _ptr(sec),
           opt("points"), opt("vpos"), opt("kept"), opt("g_emb"), opt("g_feat"), opt("g_dec"),
           _RAY_GRAIN)
        seconds.append(sec)

    if field_grads:  # whole blocks per thread
        _split(blocks, lambda b0, b1: call(b0 * _RAY_GRAIN, min(b1 * _RAY_GRAIN, n)), grain=1)
    else:
        _split(n, call, grain=_RAY_GRAIN)
    out["seconds"] = [float(v) for v in torch.stack(seconds).sum(0)]
    return out


def _wall_split(t0: float, seconds: list[float]) -> list[float]:
    """The wall time since ``t0`` in the proportion of the kernel's forward / backward time."""
    wall = time.perf_counter() - t0
    f, b = seconds
    return [wall * f / max(f + b, 1e-12), wall * b / max(f + b, 1e-12)]


class _RenderLoss(torch.autograd.Function):
    """Sum of the rays' losses; the kernel writes the gradients w.r.t. the rays in the same pass,
    and the backward only scales them."""

    @staticmethod
    def forward(ctx, origins: Tensor, dirs: Tensor, z: Tensor, depth: Tensor, rgb: Tensor,
                tab: RenderTables, params: tuple, split: list) -> Tensor:
        grads = ctx.needs_input_grad[0] or ctx.needs_input_grad[1]
        t0 = time.perf_counter()
        out = _render(tab, origins, dirs, z, depth, rgb, params, grads)
        split += _wall_split(t0, out["seconds"])
        ctx.save_for_backward(out.get("g_origins"), out.get("g_dirs"))
        ctx.dtypes = (origins.dtype, dirs.dtype)
        return out["loss"].sum().to(origins.dtype)

    @staticmethod
    def backward(ctx, grad: Tensor):
        g_o, g_d = ctx.saved_tensors
        go = gd = None
        if ctx.needs_input_grad[0]:
            go = (g_o * grad.to(g_o.dtype)).to(ctx.dtypes[0])
        if ctx.needs_input_grad[1]:
            gd = (g_d * grad.to(g_d.dtype)).to(ctx.dtypes[1])
        return go, gd, None, None, None, None, None, None


_RAY_GRAIN = 64
"""Rays below which one thread renders; also the block of rays whose decoder gradients mapping
sums together (blocks in order, so the sums do not depend on the thread split)."""


def render_loss(tab: RenderTables, origins: Tensor, dirs: Tensor, z: Tensor, depth: Tensor,
                rgb: Tensor, truncation: float, color_min_weight: float,
                weights: tuple[float, float, float, float],
                seconds: list[float] | None = None) -> Tensor:
    """The mean loss of rendering rays ``origins + z * dirs`` ((N, 3), camera z = 1
    directions, samples z (N, S) sorted) against their observed depth (N,) and colour (N, 3):
    :func:`spslam.render.render_rays` and :func:`spslam.losses.total_loss` (loss weights rgb,
    depth, sdf, free space) in one pass per ray, with the scene field frozen. Differentiable
    w.r.t. ``origins`` and ``dirs``: the kernel computes their gradient in the same pass when
    either requires it, and the backward only scales it. Agrees with the torch code to float
    rounding.

    ``seconds``, when given, receives the call's wall time split into its forward and backward
    part (two floats appended)."""
    split: list[float] = []
    if origins.shape[0] == 0:
        loss = (origins.sum() + dirs.sum()) * 0
    else:
        loss = _RenderLoss.apply(origins, dirs, z, depth, rgb, tab,
                                 (float(truncation), float(color_min_weight),
                                  *map(float, weights)), split)
    if seconds is not None:
        seconds += split or [0.0, 0.0]
    return loss


def ray_losses(tab: RenderTables, origins: Tensor, dirs: Tensor, z: Tensor, depth: Tensor,
               rgb: Tensor, truncation: float, color_min_weight: float,
               weights: tuple[float, float, float, float]) -> Tensor:
    """Each ray's loss (N,) of :func:`render_loss` (whose mean it is), forward only:
    :func:`spslam.losses.ray_losses` to float rounding."""
    n = origins.shape[0]
    if n == 0:
        return origins.new_zeros(0)
    params = (float(truncation), float(color_min_weight), *map(float, weights))
    out = _render(tab, origins, dirs, z, depth, rgb, params, False)
    return out["loss"] * n


@dataclass
class FieldGrads:
    """What :func:`render_grads` returns: the mean loss and its gradients."""

    loss: Tensor
    g_origins: Tensor
    """(N, 3), like ``g_dirs``: w.r.t. the rays."""
    g_dirs: Tensor
    embeddings: Tensor
    """(K, E) w.r.t. the corner embeddings; ``features`` (R, C) w.r.t. the tri-plane's."""
    features: Tensor
    geo: Tensor
    """W.r.t. the geometry decoder's weights, packed (:func:`pack_mlp`); ``color`` the colour
    decoder's."""
    color: Tensor
    seconds: list[float]
    """Wall time of the forward and the backward part."""


def render_grads(tab: RenderTables, origins: Tensor, dirs: Tensor, z: Tensor, depth: Tensor,
                 rgb: Tensor, truncation: float, color_min_weight: float,
                 weights: tuple[float, float, float, float]) -> FieldGrads:
    """:func:`render_loss` with the field's gradients too (mapping): the loss and its gradient
    w.r.t. the rays, the embeddings, the tri-plane features and both decoders' weights, the same
    as the torch code's to float rounding and the same bits for any thread count (the tables'
    scatter runs in ray and sample order, the decoders' sums per fixed block of rays)."""
    if origins.shape[0] == 0:
        raise ValueError("render_grads needs at least one ray")
    t0 = time.perf_counter()
    params = (float(truncation), float(color_min_weight), *map(float, weights))
    out = _render(tab, origins, dirs, z, depth, rgb, params, True, field_grads=True)
    split = _wall_split(t0, out["seconds"])
    t1 = time.perf_counter()
    inside = torch.nonzero(out["vpos"] >= 0).squeeze(1)
    coloured = torch.nonzero(out["kept"]).squeeze(1)
    jobs: list[Callable[[], Tensor]] = [
        lambda: _table_grad("trilerp", tab.embeddings, tab.vox_rows, out["vpos"], tab.voxel_size,
                            out["points"], out["g_emb"], split=False, idx=inside),
        lambda: _table_grad("triplane", tab.features, tab.origin, tab.size, tab.cell,
                            out["points"], out["g_feat"], split=False, idx=coloured)]
    # the two scatters side by side, one thread each (splitting a table's channels over threads
    # would have them write to the same cache lines)
    if torch.get_num_threads() > 1:
        g_emb, g_feat = _pool.get(2).map(lambda job: job(), jobs)
    else:
        g_emb, g_feat = (job() for job in jobs)
    g_dec = out["g_dec"][0].clone()
    for row in out["g_dec"][1:]:  # blocks in order
        g_dec += row
    n_geo = tab.geo.numel()
    split[1] += time.perf_counter() - t1
    return FieldGrads(out["loss"].sum(), out["g_origins"], out["g_dirs"], g_emb, g_feat,
                      g_dec[:n_geo], g_dec[n_geo:], split)


def unpack_mlp(packed: Tensor, linears: Sequence[torch.nn.Linear]) -> list[Tensor]:
    """:func:`pack_mlp`'s inverse: the tensors (weight, bias, weight, bias, ...) shaped as the
    layers' parameters."""
    out, k = [], 0
    for lin in linears:
        for p in (lin.weight, lin.bias):
            out.append(packed[k:k + p.numel()].view(p.shape).to(p.dtype))
            k += p.numel()
    if k != packed.numel():
        raise ValueError(f"packed size {packed.numel()} does not match the layers ({k})")
    return out
