import pytest
import torch

from spslam.keys import pack_coords, unpack_keys
from spslam.voxel_index import BLOCK, VoxelIndex


def random_voxels(n: int, seed: int, span: int = 3 * BLOCK) -> torch.Tensor:
    """Unique voxel indices around the origin, negative ones and block borders included."""
    g = torch.Generator().manual_seed(seed)
    return unpack_keys(torch.unique(pack_coords(torch.randint(-span, span, (n, 3), generator=g))))


def test_find_equals_a_dictionary_over_batches_of_additions():
    ijk = random_voxels(3000, 0)
    keys = pack_coords(ijk)
    perm = torch.randperm(keys.numel(), generator=torch.Generator().manual_seed(1))
    keys, ijk = keys[perm], ijk[perm]
    rows = torch.arange(keys.numel() * 8).view(-1, 8)
    index = VoxelIndex("cpu")
    for start in range(0, keys.numel(), 700):  # several growths, new blocks and old ones
        index.add(keys[start:start + 700], rows[start:start + 700])
    assert len(index) == keys.numel()
    where = {int(k): i for i, k in enumerate(keys.tolist())}
    queries = random_voxels(5000, 2, span=4 * BLOCK)  # present and absent, outside every block
    want = torch.tensor([where.get(int(k), -1) for k in pack_coords(queries).tolist()])
    got = index.find(queries)
    assert torch.equal(got, want) and (want >= 0).any() and (want < 0).any()
    assert torch.equal(index.rows[got[got >= 0]], rows[want[want >= 0]])
    sorted_keys, sorted_rows = index.sorted()
    assert torch.equal(sorted_keys, torch.sort(keys).values)
    assert torch.equal(sorted_rows, rows[torch.argsort(keys)])


@pytest.mark.parametrize("n", [0, 1])
def test_empty_and_single(n):
    index = VoxelIndex("cpu")
    ijk = torch.tensor([[-1, 0, 7]])
    if n:
        index.add(pack_coords(ijk), torch.arange(8).view(1, 8))
    got = index.find(torch.tensor([[-1, 0, 7], [-1, 0, 8], [7, 0, -1]]))
    assert got.tolist() == ([0, -1, -1] if n else [-1, -1, -1])
    assert len(index) == n and index.sorted()[0].numel() == n
