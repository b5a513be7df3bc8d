"""Surface extraction from the scene field, culling to what the cameras saw, and clean-up.

Conventions:

- **Grid.** Marching cubes runs on one global grid: sample ``g`` (int, per axis) sits at world
  ``g * step``. The grid is cut into blocks of ``n`` cubes per axis (``n = round(block_voxels *
  voxel_size / step)``); block ``b`` evaluates samples ``b * n ... (b + 1) * n`` (one sample of
  overlap with the next block) and owns the cubes whose lowest sample is in ``[b n, (b + 1) n)``,
  so every cube is triangulated exactly once. Only blocks that hold allocated voxels are visited,
  one at a time: memory is bounded by a block, not by the scene's box.
- **Allocated voxels only.** A sample is valid when it lies in a complete voxel of the sparse
  volume (``field.geometry`` returns ``valid``). A cube is triangulated only when its 8 samples are
  valid, so no surface is ever made in free space: the sparse volume is why there are no floaters.
- **Seams.** A marching-cubes vertex lies on a grid edge; two blocks produce the same seam vertex
  on the same edge. Vertices are welded by the edge they lie on (half-grid integer keys), which is
  exact, whatever the floating-point noise between the two evaluations.
- **Meshes** are ``vertices (V, 3) float64`` metres in the world frame, ``faces (F, 3) int64``
  (counter-clockwise seen from free space: normals point out of the surface, towards the
  cameras), ``colours (V, 3) uint8`` RGB.
- **Poses** are camera-to-world 4x4 in the OpenCV camera frame (x right, y down, z forward).
"""

from __future__ import annotations

import itertools
import threading
import warnings
from typing import Callable, Sequence

import numpy as np
import torch
from skimage.measure import marching_cubes

from .recon_metrics import visible_faces
from .volume import pack_coords, point_voxels, unpack_keys

__all__ = ["extract_mesh", "cull_mesh", "clean_mesh", "clean_mesh_numpy", "mesh_cleaner", "submesh",
           "CULL_RULES"]

CULL_RULES = ("frustum", "frustum+depth")
"""Culling rules of :func:`cull_mesh`."""

_ON_SAMPLE = 1e-6  # a vertex this close (grid units) to a sample is welded to the sample


def _empty_mesh() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return (np.zeros((0, 3), np.float64), np.zeros((0, 3), np.int64),
            np.zeros((0, 3), np.uint8))


def _evaluate(fn: Callable, points: torch.Tensor, chunk: int) -> list[np.ndarray]:
    """Apply ``fn`` (points (N, 3) -> tensor or tuple of tensors) to (N, 3) points in chunks,
    without gradients; returns the outputs concatenated, as numpy arrays."""
    outs: list[list[np.ndarray]] = []
    with torch.no_grad():
        for s in range(0, points.shape[0], chunk):
            r = fn(points[s:s + chunk])
            outs.append([t.cpu().numpy() for t in (r if isinstance(r, tuple) else (r,))])
    return [np.concatenate(parts) for parts in zip(*outs, strict=True)]


def _in_voxels(points: torch.Tensor, vox_keys: torch.Tensor, voxel_size: float) -> torch.Tensor:
    """(N,) bool: the point lies in one of the voxels with sorted keys ``vox_keys`` (the test of
    :meth:`SparseVolume.query`, without its interpolation)."""
    base, _, finite = point_voxels(points, voxel_size)
    keys = pack_coords(base, check=False)
    pos = torch.searchsorted(vox_keys, keys).clamp_max(vox_keys.numel() - 1)
    return (vox_keys[pos] == keys) & finite


def _block_cubes(voxel_size: float, step: float, block_voxels: int) -> int:
    """Cubes per block edge, n >= 1, so that a block spans at least one voxel."""
    n = max(1, int(round(block_voxels * voxel_size / step)))
    if n * step < voxel_size:
        n = int(np.ceil(voxel_size / step))
    return n


def _blocks(vox: np.ndarray, voxel_size: float, step: float, n: int) -> np.ndarray:
    """(B, 3) int64 sorted indices of the blocks owning cubes whose lowest sample lies in one of
    the (V, 3) voxels (half-open voxel extents; a small margin keeps boundary samples)."""
    width = n * step
    lo = np.floor(vox * voxel_size / width - 1e-9).astype(np.int64)
    hi = np.floor((vox + 1) * voxel_size / width - 1e-9).astype(np.int64)
    span = int((hi - lo).max())
    cands = [lo + np.array(d) for d in itertools.product(range(span + 1), repeat=3)]
    blocks = np.concatenate([c[(c <= hi).all(axis=1)] for c in cands])
    keys = np.unique(pack_coords(torch.from_numpy(blocks)).numpy())  # sorted (i, j, k)
    return unpack_keys(torch.from_numpy(keys)).numpy()


def _block_surface(field, vox_keys: torch.Tensor, block: np.ndarray, n: int, step: float,
                   device, dtype, chunk: int) -> tuple[np.ndarray, np.ndarray] | None:
    """Marching cubes in one block: (vertices (M, 3) in global grid units, faces (K, 3)) or None.

    Samples outside allocated voxels are set to +1 (free space) and the cubes touching them are
    masked out; faces with a vertex on an edge to an invalid sample are dropped as well, so the
    result does not depend on how scikit-image indexes its mask."""
    idx = np.arange(n + 1)
    g = np.stack(np.meshgrid(idx, idx, idx, indexing="ij"), -1).reshape(-1, 3) + block * n
    pts = torch.from_numpy(g * step).to(device=device, dtype=dtype)
    inside = _in_voxels(pts, vox_keys, field.volume.voxel_size)
    sel = torch.nonzero(inside).squeeze(1)
    shape = (n + 1,) * 3
    valid = np.zeros(len(g), bool)
    vol = np.ones(len(g), np.float64)  # outside allocated voxels: free space
    if sel.numel():
        tsdf, ok = _evaluate(field.geometry, pts.index_select(0, sel), chunk)
        i = sel.cpu().numpy()
        valid[i], vol[i] = ok, np.where(ok, tsdf, 1.0)
    valid, vol = valid.reshape(shape), vol.reshape(shape)
    cube = np.ones((n,) * 3, bool)
    for a, b, c in itertools.product((0, 1), repeat=3):
        cube &= valid[a:a + n, b:b + n, c:c + n]
    if not cube.any() or vol.min() > 0 or vol.max() < 0:
        return None
    mask = np.zeros(shape, bool)
    mask[1:, 1:, 1:] = cube  # scikit-image tests a cube's mask at its highest sample
    try:
        verts, faces, _, _ = marching_cubes(vol, 0.0, mask=mask, allow_degenerate=False,
                                            gradient_direction="descent")
    except RuntimeError:  # no surface crosses the valid cubes
        return None
    lo = np.clip(np.floor(verts), 0, n).astype(np.int64)
    hi = np.clip(np.ceil(verts), 0, n).astype(np.int64)
    ok = valid[tuple(lo.T)] & valid[tuple(hi.T)]
    faces = faces[ok[faces].all(axis=1)].astype(np.int64)
    return verts + block * n, faces


def _weld(g: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Merge vertices (M, 3) in grid units that lie on the same grid edge (or sample).

    Key per axis: ``2 * g`` where the coordinate is on the grid, ``2 * floor(g) + 1`` where it is
    between samples. Vertices come out sorted by key (independent of the block order); faces that
    became degenerate are dropped. Returns (vertices (V, 3), faces (F, 3) int64)."""
    if len(g) == 0:
        return g, faces
    r = np.round(g)
    key = np.where(np.abs(g - r) < _ON_SAMPLE, 2 * r, 2 * np.floor(g) + 1).astype(np.int64)
    key = pack_coords(torch.from_numpy(key)).numpy()  # sorts as (i, j, k)
    _, first, inverse = np.unique(key, return_index=True, return_inverse=True)
    f = inverse.reshape(-1)[faces]
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])]
    return g[first], f


def submesh(vertices: np.ndarray, faces: np.ndarray, keep_faces: np.ndarray,
            *vertex_data: np.ndarray) -> tuple[np.ndarray, ...]:
    """The faces where ``keep_faces`` (F,) is True, without the vertices no kept face uses.

    Returns ``(vertices (V', 3), faces (F', 3) int64, *vertex_data[V'])``; inputs are not modified.
    """
    f = np.asarray(faces, np.int64)[np.asarray(keep_faces, bool)]
    used = np.unique(f)
    remap = np.full(len(vertices), -1, np.int64)
    remap[used] = np.arange(len(used))
    return (np.asarray(vertices)[used], remap[f].reshape(-1, 3),
            *(np.asarray(d)[used] for d in vertex_data))


def extract_mesh(field, step: float = 0.02, block_voxels: int = 16,
                 device: torch.device | str | None = None,
                 chunk: int = 1 << 16) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Marching cubes (level 0) of the field's normalised TSDF over the allocated voxels.

    Args:
        field: a :class:`spslam.field.SceneField` (or any object with ``volume`` (a
            :class:`~spslam.volume.SparseVolume`), ``geometry(points (N, 3)) -> (tsdf (N,),
            valid (N,))`` and ``color(points (N, 3)) -> rgb (N, 3) in [0, 1]``).
        step: grid step, metres (> 0).
        block_voxels: block edge in voxels (>= 1); see the module docstring.
        device: where the field is evaluated; default the volume's device.
        chunk: points per field evaluation.
    Returns:
        vertices (V, 3) float64 world metres, faces (F, 3) int64, colours (V, 3) uint8 from the
        colour decoder. Empty arrays when no surface crosses the allocated voxels.
    """
    if not step > 0:
        raise ValueError(f"step must be > 0, got {step}")
    if int(block_voxels) < 1 or int(chunk) < 1:
        raise ValueError(f"block_voxels and chunk must be >= 1, got {block_voxels}, {chunk}")
    vol = field.volume
    device = vol.keys.device if device is None else torch.device(device)
    dtype = vol.embeddings.dtype
    vox_t = vol.voxel_indices().to(device)
    if vox_t.shape[0] == 0:
        return _empty_mesh()
    vox_keys = pack_coords(vox_t)  # sorted, as the indices are
    vox = vox_t.cpu().numpy()
    n = _block_cubes(vol.voxel_size, step, int(block_voxels))
    verts, faces, count = [], [], 0
    for block in _blocks(vox, vol.voxel_size, step, n):
        out = _block_surface(field, vox_keys, block, n, step, device, dtype, int(chunk))
        if out is not None and len(out[1]):
            verts.append(out[0])
            faces.append(out[1] + count)
            count += len(out[0])
    if not faces:
        return _empty_mesh()
    g, f = _weld(np.concatenate(verts), np.concatenate(faces))
    g, f = submesh(g, f, np.ones(len(f), bool))
    vertices = g * step
    pts = torch.from_numpy(vertices).to(device=device, dtype=dtype)
    (rgb,) = _evaluate(field.color, pts, int(chunk))
    colours = np.round(np.clip(rgb, 0.0, 1.0) * 255.0).astype(np.uint8)
    return vertices, f, colours


def cull_mesh(vertices: np.ndarray, faces: np.ndarray, poses, K, width: int, height: int,
              depth_maps: Sequence | np.ndarray | Callable | None = None,
              rule: str = "frustum+depth", tolerance: float = 0.03,
              frame_stride: int = 1) -> np.ndarray:
    """(F,) bool: the faces some camera observed (True = keep).

    A face is kept when its centroid is in front of some camera and projects inside its
    ``width x height`` image; with ``rule="frustum+depth"``, that camera's depth there must also be
    valid and the centroid not behind it by more than ``tolerance`` (``z <= depth + tolerance``).
    This is :func:`spslam.recon_metrics.visible_faces` with the centroid test.

    Args:
        vertices: (V, 3) world metres; faces: (F, 3) int.
        poses: (N, 4, 4) camera-to-world, OpenCV camera frame.
        K: (3, 3) pinhole intrinsics.
        depth_maps: for the depth rule: (N, H, W) z-depth in metres (0 = invalid), a sequence of
            (H, W) maps, or a callable ``i -> (H, W)``; it is called with increasing ``i``
            (0, frame_stride, ...), so it may stream frames.
        rule: one of :data:`CULL_RULES`.
        tolerance: depth tolerance, metres (>= 0).
        frame_stride: use every ``frame_stride``-th camera.
    """
    if rule not in CULL_RULES:
        raise ValueError(f"rule must be one of {CULL_RULES}, got {rule!r}")
    if rule == "frustum+depth" and depth_maps is None:
        raise ValueError("rule 'frustum+depth' needs depth_maps")
    if not tolerance >= 0:
        raise ValueError(f"tolerance must be >= 0, got {tolerance}")
    if len(faces) == 0:
        return np.zeros(0, bool)
    depth = depth_maps if rule == "frustum+depth" else None
    return visible_faces((vertices, faces), poses, K, width, height, depth,
                         depth_tolerance=float(tolerance), frame_stride=frame_stride,
                         rule="centroid")


QUADRIC_OPTIONS = {"targetperc": 0.0, "qualitythr": 0.3, "preserveboundary": False,
                   "boundaryweight": 1.0, "preservenormal": True, "preservetopology": True,
                   "optimalplacement": False, "planarquadric": False, "planarweight": 0.001,
                   "qualityweight": False, "autoclean": True, "selected": False}
"""Every option of pymeshlab's quadric edge collapse, spelled out: an option a call leaves out
keeps the value the previous call in the process set (measured: after one call with
``preserveboundary=True`` the next call without it preserved the boundary too). No optimal
placement: a collapsed edge keeps one of its two vertices, so every vertex stays on the input
surface. With it, the vertex at the quadric's minimum left the surface on noisy, open meshes
(a 300-frame 640x480 scene's culled mesh, 117k faces, to 10k: 3 vertices over 2 cm off, the
farthest 4.3 cm; to 3k: 139, the farthest 13.9 cm: spikes in a viewer), for a closer fit on
average (mean distance of the input to the 10k mesh 0.098 cm with it, 0.123 cm without)."""


def clean_mesh(vertices: np.ndarray, faces: np.ndarray, colours: np.ndarray,
               min_component_faces: int = 50, min_component_diameter: float | None = None,
               decimate_to: int | None = None
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[str, int]]:
    """Clean a coloured mesh with pymeshlab, in this order: duplicate vertices, connected
    components with fewer than ``min_component_faces`` faces, components whose bounding-box
    diagonal is below ``min_component_diameter`` metres, non-manifold edges (their faces are
    removed), unreferenced vertices, then (optional) quadric edge-collapse decimation to
    ``decimate_to`` faces (:data:`QUADRIC_OPTIONS`: every vertex stays on the input surface).
    0 or None disables a step.

    Args:
        vertices: (V, 3) float; faces: (F, 3) int; colours: (V, 3) uint8 RGB.
    Returns:
        vertices (V', 3) float64, faces (F', 3) int64, colours (V', 3) uint8, and the counts
        removed by each step (``<step>_vertices`` / ``<step>_faces``, ints).
    Raises:
        RuntimeError off the main thread: pymeshlab corrupts the heap there (the process aborts
        later, far from the cause); run it in a process of its own, as the batch does.

    Where pymeshlab is not installed (the GPU bench machine), :func:`clean_mesh_numpy` does the
    same steps, decimating by vertex clustering (see :func:`mesh_cleaner`).
    """
    if mesh_cleaner() == "numpy":
        return clean_mesh_numpy(vertices, faces, colours, min_component_faces,
                                min_component_diameter, decimate_to)
    if threading.current_thread() is not threading.main_thread():
        raise RuntimeError("clean_mesh must run on the main thread (pymeshlab corrupts the heap "
                           f"off it); called from thread {threading.current_thread().name!r}")
    import pymeshlab

    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    c = np.asarray(colours)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3 or c.shape != v.shape:
        raise ValueError(f"expected vertices (V, 3), faces (F, 3), colours (V, 3); got "
                         f"{v.shape}, {f.shape}, {c.shape}")
    steps: list[tuple[str, str, dict, bool]] = [
        ("duplicate", "meshing_remove_duplicate_vertices", {}, True)]
    steps.append(("small_component", "meshing_remove_connected_component_by_face_number",
                  {"mincomponentsize": int(min_component_faces or 0)}, bool(min_component_faces)))
    steps.append(("small_diameter", "meshing_remove_connected_component_by_diameter",
                  {"mincomponentdiag": pymeshlab.PureValue(float(min_component_diameter or 0))},
                  bool(min_component_diameter)))
    steps.append(("non_manifold", "meshing_repair_non_manifold_edges",
                  {"method": "Remove Faces"}, True))
    steps.append(("unreferenced", "meshing_remove_unreferenced_vertices", {}, True))
    steps.append(("decimation", "meshing_decimation_quadric_edge_collapse",
                  {"targetfacenum": int(decimate_to or 0), **QUADRIC_OPTIONS},
                  bool(decimate_to) and len(f) > int(decimate_to or 0)))
    removed = {f"{name}_{what}": 0 for name, *_ in steps for what in ("vertices", "faces")}
    if len(f) == 0:
        return v, f, c.astype(np.uint8), removed
    rgba = np.concatenate([c.astype(np.float64) / 255.0, np.ones((len(c), 1))], axis=1)
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=v, face_matrix=f, v_color_matrix=rgba))
    for name, filt, kwargs, enabled in steps:
        if not enabled or ms.current_mesh().face_number() == 0:
            continue
        nv, nf = ms.current_mesh().vertex_number(), ms.current_mesh().face_number()
        ms.apply_filter(filt, **kwargs)
        removed[f"{name}_vertices"] = nv - ms.current_mesh().vertex_number()
        removed[f"{name}_faces"] = nf - ms.current_mesh().face_number()
    m = ms.current_mesh()
    out_c = np.round(np.clip(m.vertex_color_matrix()[:, :3], 0, 1) * 255.0).astype(np.uint8)
    return (m.vertex_matrix().astype(np.float64), m.face_matrix().astype(np.int64), out_c,
            removed)


_CLEANER: dict[str, str] = {}


def mesh_cleaner() -> str:
    """The cleaner :func:`clean_mesh` uses: "pymeshlab" when it can be imported, else "numpy"
    (with one warning)."""
    if "name" not in _CLEANER:
        try:
            import pymeshlab  # noqa: F401
        except ImportError:
            warnings.warn("pymeshlab is not installed: meshes are cleaned by the numpy cleaner "
                          "(vertex-clustering decimation)", stacklevel=2)
            _CLEANER["name"] = "numpy"
        else:
            _CLEANER["name"] = "pymeshlab"
    return _CLEANER["name"]


def _edge_faces(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For the 3F edge uses of the faces (F, 3): the edge id (3F,) and the face (3F,)."""
    e = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    _, edge = np.unique(e, axis=0, return_inverse=True)
    return edge.reshape(-1), np.repeat(np.arange(len(faces)), 3)


def _components(faces: np.ndarray) -> tuple[int, np.ndarray]:
    """Connected components of the faces (F, 3), faces joined by a shared edge: (count,
    label (F,))."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    edge, face = _edge_faces(faces)
    incidence = coo_matrix((np.ones(len(edge)), (face, edge))).tocsr()
    return connected_components(incidence @ incidence.T, directed=False)


def clean_mesh_numpy(
    vertices: np.ndarray,
    faces: np.ndarray,
    colours: np.ndarray,
    min_component_faces: int = 50,
    min_component_diameter: float | None = None,
    decimate_to: int | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[str, int]]:
    """:func:`clean_mesh` without pymeshlab: same arguments, order of steps and result keys.
    Exact duplicate vertices are merged (the first kept; faces that collapse are dropped);
    components (faces joined by a shared edge) with fewer than ``min_component_faces`` faces or a
    bounding-box diagonal below ``min_component_diameter`` are removed with their vertices; at
    every edge shared by more than two faces the smallest go until two remain (as pymeshlab
    does; equal areas: the lower index first); unreferenced vertices are dropped. Decimation to
    ``decimate_to`` faces is vertex clustering (:func:`_cluster_decimate`), coarser than
    pymeshlab's quadric edge collapse. Safe on any thread."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    c = np.asarray(colours)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3 or c.shape != v.shape:
        raise ValueError(
            f"expected vertices (V, 3), faces (F, 3), colours (V, 3); got "
            f"{v.shape}, {f.shape}, {c.shape}"
        )
    steps = (
        "duplicate",
        "small_component",
        "small_diameter",
        "non_manifold",
        "unreferenced",
        "decimation",
    )
    removed = {f"{name}_{what}": 0 for name in steps for what in ("vertices", "faces")}
    c = c.astype(np.uint8)
    if len(f) == 0:
        return v, f, c, removed
    nv, nf = len(v), len(f)
    _, first, inverse = np.unique(v, axis=0, return_index=True, return_inverse=True)
    kept = np.sort(first)  # the first vertex of every position, in the original order
    new_of_kept = np.empty(len(v), np.int64)
    new_of_kept[kept] = np.arange(len(kept))
    f = new_of_kept[first[inverse.reshape(-1)]][f]
    v, c = v[kept], c[kept]
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])]
    removed["duplicate_vertices"], removed["duplicate_faces"] = nv - len(v), nf - len(f)
    if min_component_faces and len(f):
        nf = len(f)
        n, label = _components(f)
        f = f[np.bincount(label, minlength=n)[label] >= min_component_faces]
        removed["small_component_faces"] = nf - len(f)
        v, c, f, removed["small_component_vertices"] = _drop_unreferenced(v, c, f)
    if min_component_diameter and len(f):
        nf = len(f)
        n, label = _components(f)
        corner_label, corners = np.repeat(label, 3), v[f.reshape(-1)]
        lo, hi = np.full((n, 3), np.inf), np.full((n, 3), -np.inf)
        np.minimum.at(lo, corner_label, corners)
        np.maximum.at(hi, corner_label, corners)
        f = f[np.linalg.norm(hi - lo, axis=1)[label] >= min_component_diameter]
        removed["small_diameter_faces"] = nf - len(f)
        v, c, f, removed["small_diameter_vertices"] = _drop_unreferenced(v, c, f)
    if len(f):
        nf = len(f)
        f = _drop_non_manifold(v, f)
        removed["non_manifold_faces"] = nf - len(f)
    v, c, f, removed["unreferenced_vertices"] = _drop_unreferenced(v, c, f)
    if decimate_to and len(f) > decimate_to:
        nv, nf = len(v), len(f)
        v, f, c = _cluster_decimate(v, f, c, int(decimate_to))
        f = _drop_non_manifold(v, f)
        v, c, f, _ = _drop_unreferenced(v, c, f)
        removed["decimation_vertices"], removed["decimation_faces"] = nv - len(v), nf - len(f)
    return v, f, c, removed


def _drop_non_manifold(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """The faces without those that make an edge non-manifold: at every edge shared by more than
    two faces the smallest go until two remain (equal areas: the lower index first)."""
    if len(f) == 0:
        return f
    edge, face = _edge_faces(f)
    area = np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
    order = np.lexsort((-face, -area[face], edge))  # per edge: the largest faces first
    rank = np.arange(len(order)) - np.searchsorted(edge[order], edge[order], side="left")
    bad = np.zeros(len(f), bool)
    bad[face[order][rank >= 2]] = True
    return f[~bad]


def _cluster_decimate(v: np.ndarray, f: np.ndarray, c: np.ndarray, target: int):
    """Vertex-clustering decimation to at most ``target`` faces: vertices are merged per cell of
    a cubic grid (position and colour: the cell's mean), faces that collapse or repeat are
    dropped; the largest cell (bisected over 20 steps) that meets the target is used. Coarser than
    pymeshlab's quadric edge collapse, which it stands in for."""

    def cluster(cell: float):
        _, label = np.unique(np.floor(v / cell).astype(np.int64), axis=0, return_inverse=True)
        label = label.reshape(-1)
        g = label[f]
        g = g[(g[:, 0] != g[:, 1]) & (g[:, 1] != g[:, 2]) & (g[:, 0] != g[:, 2])]
        _, first = np.unique(np.sort(g, axis=1), axis=0, return_index=True)
        return label, g[np.sort(first)]

    ext = float(np.ptp(v, axis=0).max()) or 1.0
    lo, hi = 0.0, ext  # a cell of the mesh's size leaves (almost) nothing
    best = None
    for _ in range(20):
        mid = (lo + hi) / 2
        label, g = cluster(mid)
        if len(g) <= target:
            hi, best = mid, (label, g)
        else:
            lo = mid
    if best is None:
        best = cluster(hi)
    label, g = best
    n = label.max() + 1
    count = np.bincount(label, minlength=n)[:, None]
    pos = np.zeros((n, 3))
    np.add.at(pos, label, v)
    col = np.zeros((n, 3))
    np.add.at(col, label, c.astype(np.float64))
    return pos / count, g, np.round(col / count).astype(np.uint8)


def _drop_unreferenced(v: np.ndarray, c: np.ndarray, f: np.ndarray):
    """Vertices and colours that no face uses removed, faces renumbered; and how many went."""
    used = np.zeros(len(v), bool)
    used[f.reshape(-1)] = True
    return v[used], c[used], (np.cumsum(used) - 1)[f], int(len(v) - used.sum())
