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
import warnings
from pathlib import Path

import torch
from torch import Tensor

from ..threads import GrowingPool

__all__ = ["available", "usable", "set_enabled", "use", "voxel_find", "trilerp", "triplane"]

_SOURCE = Path(__file__).with_name("kernels.c")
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
        subprocess.run([cc, *_FLAGS, "-o", tmp, str(_SOURCE), "-lm"], check=True,
                       capture_output=True, timeout=120)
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
                _state["lib"] = _declare(ctypes.CDLL(str(_build(_SOURCE.read_bytes()))))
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
        # d, aux0, aux1, scale, points, n, grad, k0, k1, g_table
        "trilerp_bwd_table": [N, P, P, D, P, N, P, N, N, P],
        "triplane_bwd_table": [N, P, P, D, P, N, P, N, N, P],
    }
    for name, args in sig.items():
        for s in ("f", "d"):
            fn = getattr(lib, f"{name}_{s}")
            fn.argtypes, fn.restype = args, None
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
        if ctx.needs_input_grad[1]:  # channels split: each row's sum in point order
            g_table = torch.zeros_like(table)
            fn = _fn(f"{kind}_bwd_table", table.dtype)
            _split(d, lambda k0, k1: fn(d, _ptr(aux0), _ptr(aux1), scale, _ptr(points), n,
                                        _ptr(grad), k0, k1, _ptr(g_table)), grain=1)
        if ctx.needs_input_grad[2]:
            g_pts = torch.empty_like(points)
            fn = _fn(f"{kind}_bwd_pts", table.dtype)
            _split(n, lambda lo, hi: fn(_ptr(table), d, _ptr(aux0), _ptr(aux1), scale,
                                        _ptr(points), lo, hi, _ptr(grad), _ptr(g_pts)))
        return None, g_table, g_pts, None, None, None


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
