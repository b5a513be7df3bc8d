"""Weighted row gathers: ``out[n] = sum_k w[n, k] * table[rows[n, k]]``.

The sparse volume's trilinear interpolation (8 corners per point) is this operation. Its backward
pass scatters with ``index_add_`` in a single pass, instead of
the sort that ``F.embedding_bag``'s dense backward does on the CPU (which cost about 40 % of a
mapping iteration there). Deterministic on the CPU.
"""

from __future__ import annotations

import torch
from torch import Tensor

SYNC_FREE: bool | None = None
"""The sync-free (dense) query paths of the field and the renderer: None uses them for CUDA
tensors only (where a host sync per query costs more than the work it saves), True / False forces
them on or off (tests compare the two). On the CPU the compact paths (only the samples that need
it are decoded) are faster and are the reference."""


def sync_free(t: Tensor) -> bool:
    """Whether queries of ``t`` take the sync-free paths (see :data:`SYNC_FREE`)."""
    return t.is_cuda if SYNC_FREE is None else SYNC_FREE


class _WeightedGather(torch.autograd.Function):
    @staticmethod
    def forward(ctx, table: Tensor, rows: Tensor, w: Tensor) -> Tensor:
        n, k = rows.shape
        flat = rows.reshape(-1)
        picked = table.index_select(0, flat).view(n, k, -1)
        # the rows picked are what the weights' gradient needs: keep them rather than gather twice
        ctx.save_for_backward(picked if ctx.needs_input_grad[2] else None, rows, w)
        ctx.table_shape = table.shape
        return torch.einsum("nkc,nk->nc", picked, w)

    @staticmethod
    def backward(ctx, grad: Tensor):
        picked, rows, w = ctx.saved_tensors
        n, k = rows.shape
        g_table = g_w = None
        if ctx.needs_input_grad[0]:
            contrib = (grad[:, None, :] * w[..., None]).reshape(n * k, -1)
            g_table = grad.new_zeros(ctx.table_shape).index_add_(0, rows.reshape(-1), contrib)
        if ctx.needs_input_grad[2]:
            g_w = torch.einsum("nkc,nc->nk", picked, grad)
        return g_table, None, g_w


def weighted_gather(table: Tensor, rows: Tensor, w: Tensor) -> Tensor:
    """Weighted sum of table rows.

    Args:
        table: (R, C) values (differentiable).
        rows: (N, k) int64 row indices into ``table`` (all valid: callers zero the weights of
            missing entries).
        w: (N, k) weights (differentiable).
    Returns:
        (N, C).
    """
    if table.ndim != 2 or rows.ndim != 2 or w.shape != rows.shape:
        raise ValueError(f"expected table (R, C), rows (N, k), w (N, k); got {tuple(table.shape)}, "
                         f"{tuple(rows.shape)}, {tuple(w.shape)}")
    if rows.shape[0] == 0 or table.shape[0] == 0:
        return table.new_zeros(rows.shape[0], table.shape[1]) + 0 * w.sum()
    return _WeightedGather.apply(table, rows, w.to(table.dtype))
