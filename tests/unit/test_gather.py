import pytest
import torch
import torch.nn.functional as F

from spslam.gather import weighted_gather


def _case(dtype=torch.float64, n=7, k=4, r=5, c=3):
    g = torch.Generator().manual_seed(0)
    table = torch.randn(r, c, generator=g, dtype=dtype, requires_grad=True)
    rows = torch.randint(0, r, (n, k), generator=g)
    w = torch.rand(n, k, generator=g, dtype=dtype, requires_grad=True)
    return table, rows, w


def test_matches_embedding_bag():
    table, rows, w = _case(torch.float32)
    ref = F.embedding_bag(rows, table, per_sample_weights=w, mode="sum")
    torch.testing.assert_close(weighted_gather(table, rows, w), ref)


def test_known_value():
    table = torch.tensor([[1.0, 0.0], [0.0, 2.0]])
    rows = torch.tensor([[0, 1], [1, 1]])
    w = torch.tensor([[0.25, 0.75], [0.5, 0.5]])
    torch.testing.assert_close(weighted_gather(table, rows, w),
                               torch.tensor([[0.25, 1.5], [0.0, 2.0]]))


def test_gradcheck_float64():
    table, rows, w = _case()
    assert torch.autograd.gradcheck(lambda t, ww: weighted_gather(t, rows, ww), (table, w))


def test_repeated_rows_accumulate_and_empty_inputs():
    table = torch.zeros(3, 2, requires_grad=True)
    rows = torch.tensor([[2, 2, 2]])
    weighted_gather(table, rows, torch.ones(1, 3)).sum().backward()
    assert table.grad[2].tolist() == [3.0, 3.0] and table.grad[:2].abs().sum() == 0
    assert weighted_gather(table, rows[:0], torch.ones(0, 3)).shape == (0, 2)


def test_bad_shapes():
    with pytest.raises(ValueError):
        weighted_gather(torch.zeros(3, 2), torch.zeros(4, 2, dtype=torch.long), torch.zeros(4, 3))
