import io

import pytest
import torch
from torch.autograd import gradcheck

from spslam.volume import CORNER_OFFSETS, SparseVolume, dilate_keys, pack_coords, unpack_keys

VS = 0.04


def corner_keys(ijk) -> torch.Tensor:
    return pack_coords(torch.as_tensor(ijk, dtype=torch.int64))


def one_voxel_volume(dtype=torch.float64, base=(0, 0, 0)) -> SparseVolume:
    """Volume with the 8 corners of one voxel; embedding of corner c = (c_x, c_y, c_z, 1, 0...)."""
    vol = SparseVolume(VS, 8, dtype=dtype)
    ijk = torch.tensor(base) + CORNER_OFFSETS
    codes = torch.zeros(8, 8, dtype=dtype)
    codes[:, :3] = ijk.to(dtype)
    codes[:, 3] = 1
    vol.fuse(pack_coords(ijk), codes, torch.ones(8, dtype=dtype))
    return vol


def test_pack_unpack_round_trip_and_range():
    ijk = torch.tensor([[0, 0, 0], [-5, 7, -1], [2**20 - 1, -2**20, 3]])
    assert torch.equal(unpack_keys(pack_coords(ijk)), ijk)
    keys = pack_coords(torch.tensor([[0, 0, 1], [0, 1, 0], [1, 0, 0], [-1, 5, 5]]))
    assert torch.equal(torch.argsort(keys), torch.tensor([3, 0, 1, 2]))  # lexicographic (i, j, k)
    with pytest.raises(ValueError):
        pack_coords(torch.tensor([[2**20, 0, 0]]))
    with pytest.raises(ValueError):
        pack_coords(torch.zeros(3, 2))


def test_dilate_keys_counts():
    k = corner_keys([[0, 0, 0]])
    assert dilate_keys(k, 0).numel() == 1
    d = dilate_keys(k, 1)
    assert d.numel() == 27
    assert (unpack_keys(d).abs() <= 1).all()
    two = dilate_keys(corner_keys([[0, 0, 0], [1, 0, 0]]), 2)
    assert two.numel() == 6 * 5 * 5
    assert dilate_keys(torch.zeros(0, dtype=torch.int64), 3).numel() == 0


def test_trilinear_known_values():
    vol = one_voxel_volume(base=(2, -3, 5))
    frac = torch.tensor([[0.5, 0.5, 0.5], [0.0, 0.0, 0.0], [0.25, 0.75, 0.1], [0.999, 0.5, 0.2]],
                        dtype=torch.float64)
    g = torch.tensor([2.0, -3.0, 5.0], dtype=torch.float64) + frac
    feat, valid = vol.query(g * VS)
    assert valid.all()
    # embeddings are linear in the corner coordinates, so trilinear interpolation is exact
    assert torch.allclose(feat[:, :3], g, atol=1e-9)
    assert torch.allclose(feat[:, 3], torch.ones(4, dtype=torch.float64))
    assert (feat[:, 4:] == 0).all()


def test_query_outside_is_invalid_never_raises():
    vol = one_voxel_volume()
    pts = torch.tensor([[0.05, 0.01, 0.01],  # the neighbouring voxel: corners missing
                        [-0.001, 0.02, 0.02], [1e9, 0, 0], [float("nan"), 0, 0],
                        [float("inf"), 0, 0], [0.02, 0.02, 0.02]], dtype=torch.float64)
    feat, valid = vol.query(pts)
    assert valid.tolist() == [False] * 5 + [True]
    assert (feat[:5] == 0).all()
    empty = SparseVolume(VS, 8)
    f, v = empty.query(torch.rand(4, 3))
    assert f.shape == (4, 8) and not v.any()
    f, v = vol.query(torch.zeros(0, 3, dtype=torch.float64))
    assert f.shape == (0, 8) and v.shape == (0,)
    with pytest.raises(ValueError):
        vol.query(torch.zeros(3, 2))


def test_fusion_equation_two_frames():
    vol = SparseVolume(VS, 8, dtype=torch.float64)
    k = corner_keys([[0, 0, 0], [1, 0, 0]])
    v1, w1 = torch.randn(2, 8, dtype=torch.float64), torch.tensor([0.25, 1.0], dtype=torch.float64)
    assert vol.fuse(k, v1, w1) == 2
    k2 = corner_keys([[1, 0, 0], [5, 5, 5]])
    v2, w2 = torch.randn(2, 8, dtype=torch.float64), torch.tensor([0.5, 0.75], dtype=torch.float64)
    assert vol.fuse(k2, v2, w2) == 1
    rows, found = vol.lookup(corner_keys([[0, 0, 0], [1, 0, 0], [5, 5, 5]]))
    assert found.all()
    emb, w = vol.embeddings.detach()[rows], vol.weights[rows]
    assert torch.allclose(emb[0], v1[0]) and w[0] == 0.25
    assert torch.allclose(emb[1], (v1[1] * 1.0 + v2[0] * 0.5) / 1.5)
    assert w[1] == 1.5
    assert torch.allclose(emb[2], v2[1]) and w[2] == 0.75


def test_residual_fusion_keeps_what_mapping_learned():
    """mode='residual': the prior is the weighted average of the codes, and the embedding moves
    by the prior's change, so an offset learned by mapping survives the fusion."""
    vol = SparseVolume(VS, 8, dtype=torch.float64)
    k = corner_keys([[0, 0, 0]])
    v1, v2 = (torch.randn(1, 8, dtype=torch.float64) for _ in range(2))
    one = torch.ones(1, dtype=torch.float64)
    vol.fuse(k, v1, one, mode="residual")
    learned = torch.full((1, 8), 0.5, dtype=torch.float64)
    with torch.no_grad():
        vol.embeddings += learned  # what mapping did
    vol.fuse(k, v2, 3 * one, mode="residual")
    prior = (v1 + 3 * v2) / 4
    assert torch.allclose(vol.prior, prior)
    assert torch.allclose(vol.embeddings.detach(), prior + learned)
    # the paper's 'average' mode pulls the learned offset towards the new code instead
    avg = SparseVolume(VS, 8, dtype=torch.float64)
    avg.fuse(k, v1, one)
    with torch.no_grad():
        avg.embeddings += learned
    avg.fuse(k, v2, 3 * one)
    assert torch.allclose(avg.embeddings.detach(), ((v1 + learned) + 3 * v2) / 4)
    with pytest.raises(ValueError):
        vol.fuse(k, v1, one, mode="sideways")


def test_fusion_off_only_inserts():
    vol = SparseVolume(VS, 8)
    k = corner_keys([[0, 0, 0]])
    vol.fuse(k, torch.ones(1, 8), torch.ones(1), fusion=False)
    vol.fuse(corner_keys([[0, 0, 0], [0, 0, 1]]), torch.full((2, 8), 3.0), torch.ones(2),
             fusion=False)
    rows, _ = vol.lookup(corner_keys([[0, 0, 0], [0, 0, 1]]))
    assert torch.equal(vol.embeddings.detach()[rows[0]], torch.ones(8))
    assert torch.equal(vol.embeddings.detach()[rows[1]], torch.full((8,), 3.0))
    assert vol.weights[rows[0]] == 1


def test_allocate_zero_weight_then_fuse_replaces_and_rows_append_only():
    vol = SparseVolume(VS, 8)
    vol.fuse(corner_keys([[0, 0, 0]]), torch.ones(1, 8), torch.ones(1))
    assert vol.allocate(dilate_keys(corner_keys([[0, 0, 0]]), 1)) == 26
    assert vol.allocate(corner_keys([[1, 1, 1]])) == 0
    assert vol.num_corners == 27 and vol.keys[0] == corner_keys([[0, 0, 0]])[0]
    before = vol.keys.clone()
    vol.fuse(corner_keys([[1, 1, 1], [9, 9, 9]]), torch.full((2, 8), 2.0), torch.ones(2) * 0.5)
    assert torch.equal(vol.keys[:27], before)  # old rows keep their index
    rows, _ = vol.lookup(corner_keys([[1, 1, 1]]))
    assert torch.equal(vol.embeddings.detach()[rows[0]], torch.full((8,), 2.0))
    assert vol.embeddings.requires_grad and vol.embeddings.is_leaf


def test_fuse_shape_errors():
    vol = SparseVolume(VS, 8)
    with pytest.raises(ValueError):
        vol.fuse(corner_keys([[0, 0, 0]]), torch.ones(1, 7), torch.ones(1))
    with pytest.raises(ValueError):
        vol.fuse(corner_keys([[0, 0, 0]]), torch.ones(1, 8), torch.ones(2))


def test_gradcheck_embeddings_and_points():
    vol = one_voxel_volume()
    vol.embeddings.data.normal_(generator=torch.Generator().manual_seed(0))
    pts = torch.tensor([[0.3, 0.6, 0.2], [0.8, 0.1, 0.55]], dtype=torch.float64) * VS
    emb = vol.embeddings.detach().clone().requires_grad_(True)

    def func(e, p):
        return torch.func.functional_call(vol, {"embeddings": e}, (p,))[0]

    assert gradcheck(func, (emb, pts.requires_grad_(True)))


def test_inspection_helpers():
    vol = one_voxel_volume(dtype=torch.float32, base=(1, 2, 3))
    assert vol.num_voxels == 1
    assert torch.allclose(vol.voxel_centres(), torch.tensor([[1.5, 2.5, 3.5]]) * VS)
    lo, hi = vol.bounds()
    assert torch.allclose(lo, torch.tensor([1.0, 2.0, 3.0]) * VS)
    assert torch.allclose(hi, torch.tensor([2.0, 3.0, 4.0]) * VS)
    # keys, emb, w, prior, settled, index
    assert vol.nbytes == 8 * (8 + 8 * 4 + 4 + 8 * 4 + 1 + 8 + 8)
    empty = SparseVolume(VS, 8)
    assert empty.bounds() is None and empty.num_voxels == 0
    assert empty.voxel_centres().shape == (0, 3)


def test_state_dict_round_trip_safe_load():
    vol = one_voxel_volume(dtype=torch.float32)
    vol.allocate(dilate_keys(vol.keys, 1))
    buf = io.BytesIO()
    torch.save(vol.state_dict(), buf)
    buf.seek(0)
    state = torch.load(buf, weights_only=True)
    assert set(state) == {"keys", "embeddings", "weights", "prior", "settled", "marks"}
    fresh = SparseVolume(VS, 8)
    fresh.load_state_dict(state)
    assert torch.equal(fresh.keys, vol.keys) and torch.equal(fresh.weights, vol.weights)
    assert torch.equal(fresh.settled, vol.weights > 0)
    assert torch.equal(fresh.embeddings, vol.embeddings) and fresh.embeddings.requires_grad
    pts = torch.rand(50, 3) * 0.12 - 0.04
    assert torch.equal(fresh.query(pts)[0], vol.query(pts)[0])
    bad = dict(state, weights=state["weights"][:-1])
    with pytest.raises(RuntimeError):
        SparseVolume(VS, 8).load_state_dict(bad)
    with pytest.raises(RuntimeError):
        SparseVolume(VS, 8).load_state_dict({"keys": state["keys"]})


def _brute_force_voxels(vol):
    """(key, rows) of every complete voxel, by checking the 8 corners of every corner's voxel."""
    row_of = {int(k): r for r, k in enumerate(vol.keys.tolist())}
    table = {}
    for key in vol.keys.tolist():
        ijk = unpack_keys(torch.tensor([key]))[0]
        corners = pack_coords(ijk[None] + CORNER_OFFSETS).tolist()
        if all(c in row_of for c in corners):
            table[key] = [row_of[c] for c in corners]
    return table


def test_voxel_table_extended_after_growth_equals_full_rebuild():
    vol = SparseVolume(VS, 8)
    g = torch.Generator().manual_seed(0)
    for step in range(5):
        ijk = torch.randint(-4, 4, (30, 3), generator=g)
        vol.allocate(dilate_keys(pack_coords(ijk), step % 2))
        if step != 1:  # also when several growths happen between two queries
            keys, rows = vol._voxel_table()
            want = _brute_force_voxels(vol)
            assert keys.tolist() == sorted(want)
            assert rows.tolist() == [want[k] for k in sorted(want)]
            assert vol.num_voxels == len(want)
    assert vol.num_voxels > 0
    fresh = SparseVolume(VS, 8)
    fresh.load_state_dict(vol.state_dict())
    assert torch.equal(fresh._voxel_table()[0], vol._voxel_table()[0])
    assert torch.equal(fresh._voxel_table()[1], vol._voxel_table()[1])
