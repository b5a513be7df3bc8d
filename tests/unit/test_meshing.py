"""Mesh extraction over the allocated voxels, culling to the cameras, pymeshlab clean-up."""

import itertools

import numpy as np
import pytest
import torch
import trimesh

from spslam.meshing import clean_mesh, cull_mesh, extract_mesh, submesh
from spslam.volume import SparseVolume, pack_coords

VOX = 0.04


class AnalyticField:
    """A stand-in for SceneField: an analytic SDF (metres) on a real SparseVolume."""

    def __init__(self, sdf, volume: SparseVolume, truncation: float = 0.08):
        self.sdf, self.volume, self.tr = sdf, volume, truncation

    def geometry(self, points):
        _, valid = self.volume.query(points)
        t = torch.clamp(self.sdf(points.double()) / self.tr, -1, 1).to(points.dtype)
        return torch.where(valid, t, torch.ones_like(t)), valid

    def color(self, points):
        return torch.clamp(points * 0.5 + 0.5, 0, 1)


def _volume(voxels: np.ndarray) -> SparseVolume:
    """A SparseVolume whose complete voxels include the given (V, 3) voxel indices."""
    vol = SparseVolume(VOX)
    corners = torch.from_numpy(voxels)[:, None, :] + torch.tensor(
        list(itertools.product((0, 1), repeat=3)))
    vol.allocate(pack_coords(corners.reshape(-1, 3)))
    return vol


def _grid_voxels(lo, hi) -> np.ndarray:
    axes = [np.arange(a, b) for a, b in zip(lo, hi, strict=True)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)


def _sphere(radius=0.3, centre=(0.05, -0.02, 0.01), band=2):
    c = torch.tensor(centre, dtype=torch.float64)
    vox = _grid_voxels((-12, -12, -12), (12, 12, 12))
    d = np.linalg.norm((vox + 0.5) * VOX - np.array(centre), axis=1) - radius
    vol = _volume(vox[np.abs(d) < band * VOX])
    return AnalyticField(lambda p: (p - c).norm(dim=-1) - radius, vol), np.array(centre), radius


def test_sphere_surface_is_reproduced():
    field, c, r = _sphere()
    v, f, col = extract_mesh(field, step=0.02, block_voxels=4)
    assert v.dtype == np.float64 and f.dtype == np.int64 and col.dtype == np.uint8
    assert v.shape[1] == 3 and col.shape == v.shape and len(f) > 1000
    err = np.abs(np.linalg.norm(v - c, axis=1) - r)
    assert err.max() < 0.003, err.max()
    mesh = trimesh.Trimesh(v, f, process=False)
    assert mesh.is_watertight  # the block seams are welded
    normals_out = np.einsum("ij,ij->i", mesh.face_normals, mesh.triangles_center - c)
    assert (normals_out > 0).all()  # faces face free space
    expect = np.round(np.clip(v * 0.5 + 0.5, 0, 1) * 255)
    assert np.abs(col.astype(float) - expect).max() <= 1


def test_block_size_does_not_change_the_mesh():
    field, _, _ = _sphere()
    a = extract_mesh(field, step=0.02, block_voxels=2)
    b = extract_mesh(field, step=0.02, block_voxels=16)
    assert a[0].shape == b[0].shape and a[1].shape == b[1].shape
    # vertices come sorted by grid edge; scikit-image returns float32 block-local positions
    np.testing.assert_allclose(a[0], b[0], rtol=0, atol=1e-7)

    def canon(faces):
        rot = np.array([np.roll(fc, -int(np.argmin(fc))) for fc in faces])
        return rot[np.lexsort(rot.T[::-1])]

    np.testing.assert_array_equal(canon(a[1]), canon(b[1]))


def test_no_faces_outside_allocated_voxels():
    """A field with surfaces everywhere, allocated in a slab only, gives faces only in the slab."""
    lo, hi = np.array([-5, -4, 2]), np.array([6, 5, 5])
    vol = _volume(_grid_voxels(lo, hi))
    field = AnalyticField(lambda p: 0.03 * torch.sin(p.sum(-1) * 40.0), vol)
    v, f, _ = extract_mesh(field, step=0.01, block_voxels=3)
    assert len(f) > 100
    # samples on the slab's upper faces lie in unallocated voxels: the last valid ones are a step in
    assert (v >= lo * VOX - 1e-9).all() and (v <= hi * VOX - 0.01 + 1e-9).all()


def test_empty_volume_and_bad_arguments():
    field = AnalyticField(lambda p: p[:, 0], SparseVolume(VOX))
    v, f, c = extract_mesh(field)
    assert v.shape == (0, 3) and f.shape == (0, 3) and c.shape == (0, 3)
    with pytest.raises(ValueError):
        extract_mesh(field, step=0)


# ---------------------------------------------------------------------------------------------
# culling

K = np.array([[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]])
W, H = 64, 48


def _wall(z, half=0.3, n=6, x0=0.0):
    """A square wall of 2 n^2 faces at depth z (normal along z), centred on (x0, 0)."""
    s = np.linspace(-half, half, n + 1)
    xx, yy = np.meshgrid(s + x0, s, indexing="ij")
    v = np.stack([xx.ravel(), yy.ravel(), np.full(xx.size, z)], -1)
    i = np.arange(n)[:, None] * (n + 1) + np.arange(n)[None, :]
    i = i.ravel()
    f = np.concatenate([np.stack([i, i + n + 1, i + 1], -1),
                        np.stack([i + 1, i + n + 1, i + n + 2], -1)])
    return v, f


def _concat(*meshes):
    vs, fs, k = [], [], 0
    for v, f in meshes:
        vs.append(v)
        fs.append(f + k)
        k += len(v)
    return np.concatenate(vs), np.concatenate(fs)


def test_cull_removes_unseen_walls():
    """Camera at the origin looking along +z inside a box: the wall behind it and a wall far to
    the side are removed, every face of them; the seen wall is kept whole."""
    seen, behind, side = _wall(1.0), _wall(-1.0), _wall(0.8, x0=3.0)
    v, f = _concat(seen, behind, side)
    keep = cull_mesh(v, f, np.eye(4)[None], K, W, H, rule="frustum")
    n = len(seen[1])
    assert keep[:n].all() and not keep[n:].any()
    # a second camera turned around sees the back wall
    turn = np.diag([-1.0, 1.0, -1.0, 1.0])
    keep2 = cull_mesh(v, f, np.stack([np.eye(4), turn]), K, W, H, rule="frustum")
    assert keep2[:2 * n].all() and not keep2[2 * n:].any()


def test_depth_rule_removes_faces_behind_the_observed_depth():
    front, near_behind, far_behind = _wall(1.0, 0.1), _wall(1.03, 0.1), _wall(1.5, 0.1)
    v, f = _concat(front, near_behind, far_behind)
    depth = np.ones((1, H, W))
    n = len(front[1])
    frustum = cull_mesh(v, f, np.eye(4)[None], K, W, H, rule="frustum")
    assert frustum.all()
    keep = cull_mesh(v, f, np.eye(4)[None], K, W, H, depth_maps=depth, tolerance=0.05)
    assert keep[:2 * n].all() and not keep[2 * n:].any()
    depth[:] = 0  # no valid depth: nothing observed
    assert not cull_mesh(v, f, np.eye(4)[None], K, W, H, depth_maps=depth).any()
    with pytest.raises(ValueError):
        cull_mesh(v, f, np.eye(4)[None], K, W, H, rule="frustum+depth")
    with pytest.raises(ValueError):
        cull_mesh(v, f, np.eye(4)[None], K, W, H, rule="nope")


# ---------------------------------------------------------------------------------------------
# clean-up


def test_clean_removes_small_floating_component():
    big = _wall(1.0, 0.5, 20)  # 800 faces
    small = _wall(3.0, 0.01, 1)  # 2 faces, far away
    v, f = _concat(big, small)
    v = np.concatenate([v, v[:1]])  # a duplicate of vertex 0, used by face 0 instead of it
    f[0, 0] = len(v) - 1
    col = (np.arange(len(v))[:, None] * [1, 3, 7] % 256).astype(np.uint8)
    vo, fo, co, removed = clean_mesh(v, f, col, min_component_faces=10)
    assert removed["small_component_faces"] == 2
    assert removed["duplicate_vertices"] == 1
    assert len(fo) == 800 and vo.shape == co.shape and co.dtype == np.uint8
    # colours travel with their vertices
    lookup = {tuple(np.round(p, 9)): tuple(c) for p, c in zip(v[:-1], col[:-1], strict=True)}
    assert all(lookup[tuple(np.round(p, 9))] == tuple(c) for p, c in zip(vo, co, strict=True))
    _, fd, _, rd = clean_mesh(v, f, col, min_component_faces=10, decimate_to=200)
    assert len(fd) <= 210 and rd["decimation_faces"] > 500


def test_clean_refuses_to_run_off_the_main_thread():
    """pymeshlab corrupts the heap off the main thread (how a Dask worker runs a task): an error
    at the call instead of an abort later. The batch runs stages in a child's main thread."""
    import threading

    v, f = _wall(1.0, 0.5, 4)
    col = np.zeros_like(v, dtype=np.uint8)
    errors = []

    def call():
        try:
            clean_mesh(v, f, col)
        except RuntimeError as e:
            errors.append(str(e))

    t = threading.Thread(target=call, name="dask-worker-like")
    t.start()
    t.join()
    assert len(errors) == 1 and "main thread" in errors[0] and "dask-worker-like" in errors[0]


def test_submesh_drops_unused_vertices():
    v, f = _wall(1.0, 0.3, 2)
    c = np.arange(len(v) * 3).reshape(-1, 3)
    vs, fs, cs = submesh(v, f, np.arange(len(f)) < 2, c)
    assert len(fs) == 2 and len(vs) == len(np.unique(f[:2])) and cs.shape == vs.shape
    np.testing.assert_array_equal(vs[fs], v[f[:2]])


# ---------------------------------------------------------------------------------------------
# the numpy cleaner (used where pymeshlab is not installed)


def _noisy_sphere_mesh():
    """A marching-cubes sphere plus two small floating pieces and one non-manifold fin."""
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=0.5)
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    chip, cf = _wall(3.0, 0.01, 1)  # 2 faces, far away
    v2, f2 = _concat((v, f), (chip, cf))
    a, b = f2[0, 0], f2[0, 1]  # a third face on the edge (a, b): non-manifold
    v3 = np.concatenate([v2, [v2[a] * 1.02]])  # a small fin: the smallest face goes
    f3 = np.concatenate([f2, [[a, b, len(v3) - 1]]])
    return v3, f3, (np.arange(len(v3))[:, None] * [5, 11, 17] % 256).astype(np.uint8)


@pytest.mark.parametrize("diameter", [None, 0.1])
def test_numpy_cleaner_matches_pymeshlab(diameter):
    from spslam.meshing import clean_mesh_numpy

    v, f, col = _noisy_sphere_mesh()
    v = np.concatenate([v, v[:1]])  # a duplicate of vertex 0, used by face 0 instead of it
    col = np.concatenate([col, col[:1]])
    f[np.flatnonzero((f == 0).any(axis=1))[0]] = np.where(
        f[np.flatnonzero((f == 0).any(axis=1))[0]] == 0, len(v) - 1,
        f[np.flatnonzero((f == 0).any(axis=1))[0]])
    ref = clean_mesh(v, f, col, min_component_faces=10 if diameter is None else 0,
                     min_component_diameter=diameter)
    got = clean_mesh_numpy(v, f, col, min_component_faces=10 if diameter is None else 0,
                           min_component_diameter=diameter)
    assert got[3] == ref[3]
    assert got[3]["duplicate_vertices"] == 1 and got[3]["non_manifold_faces"] == 1
    assert got[3]["small_component_faces" if diameter is None else "small_diameter_faces"] == 2
    # the same surface: the same set of triangles with the same colours at their corners
    key = lambda vv, ff, cc: sorted(map(tuple, np.round(np.concatenate(  # noqa: E731
        [vv[ff].reshape(len(ff), -1), cc[ff].reshape(len(ff), -1)], axis=1), 9)))
    assert key(*got[:3]) == key(*ref[:3])
    assert got[1].max() < len(got[0]) and len(np.unique(got[1])) == len(got[0])  # all used
    assert len(got[0]) == len(np.unique(ref[0][np.unique(ref[1])], axis=0))


def test_numpy_cleaner_runs_off_the_main_thread_and_is_used_without_pymeshlab(monkeypatch):
    import threading

    import spslam.meshing as meshing

    monkeypatch.setattr(meshing, "_CLEANER", {"name": "numpy"})
    v, f, col = _noisy_sphere_mesh()
    out = []
    t = threading.Thread(target=lambda: out.append(meshing.clean_mesh(v, f, col, 10)))
    t.start()
    t.join()
    assert len(out) == 1 and out[0][3]["non_manifold_faces"] == 1


def test_numpy_cleaner_decimates_to_the_target_on_the_surface():
    from spslam.meshing import clean_mesh_numpy

    mesh = trimesh.creation.icosphere(subdivisions=5, radius=0.5)  # 20480 faces
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    col = np.full_like(v, 200, dtype=np.uint8)
    vo, fo, co, removed = clean_mesh_numpy(v, f, col, min_component_faces=0, decimate_to=2000)
    assert 1000 <= len(fo) <= 2000 and removed["decimation_faces"] == len(f) - len(fo)
    assert removed["decimation_vertices"] == len(v) - len(vo) and (co == 200).all()
    r = np.linalg.norm(vo, axis=1)
    assert np.abs(r - 0.5).max() < 0.02  # the merged vertices stay near the sphere
    out = trimesh.Trimesh(vo, fo, process=False)
    assert abs(out.area - mesh.area) / mesh.area < 0.05


def _noisy_sheet(n: int = 120, noise: float = 0.005, seed: int = 0):
    """An open, gently curved 1.2 m sheet of 2(n-1)^2 faces with depth-like noise (metres)."""
    rng = np.random.default_rng(seed)
    x, y = np.meshgrid(np.linspace(0, 1.2, n), np.linspace(0, 1.2, n))
    z = 0.05 * np.sin(4 * x) * np.cos(3 * y) + rng.normal(0, noise, x.shape)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = (idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(),
                  idx[1:, 1:].ravel())
    f = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    return np.stack([x, y, z], -1).reshape(-1, 3), f


@pytest.mark.parametrize("target", [2000, 500])
def test_decimation_keeps_every_vertex_on_the_surface(target):
    """Quadric decimation of a noisy open sheet: no vertex leaves the input surface (with the
    quadric's optimal placement some landed 1.5-1.8 cm off it: spikes in a viewer)."""
    o3d = pytest.importorskip("open3d")
    v, f = _noisy_sheet()
    vo, fo, _, removed = clean_mesh(v, f, np.zeros_like(v, dtype=np.uint8),
                                    min_component_faces=0, decimate_to=target)
    assert target * 0.9 <= len(fo) <= target and removed["decimation_faces"] == len(f) - len(fo)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(f.astype(np.uint32)))
    d = scene.compute_distance(o3d.core.Tensor(vo.astype(np.float32))).numpy()
    assert d.max() < 1e-5, d.max()


def test_decimation_options_do_not_carry_over_between_calls():
    """pymeshlab keeps an option a call sets for later calls that leave it out: every call
    spells out all of them, so the same input decimates the same way whatever ran before."""
    pymeshlab = pytest.importorskip("pymeshlab")
    v, f = _noisy_sheet(60)
    col = np.zeros_like(v, dtype=np.uint8)
    first = clean_mesh(v, f, col, min_component_faces=0, decimate_to=400)
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=v, face_matrix=f))
    ms.apply_filter("meshing_decimation_quadric_edge_collapse", targetfacenum=400,
                    preserveboundary=True, optimalplacement=True, planarquadric=True)
    again = clean_mesh(v, f, col, min_component_faces=0, decimate_to=400)
    np.testing.assert_array_equal(first[0], again[0])
    np.testing.assert_array_equal(first[1], again[1])
