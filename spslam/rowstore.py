"""Append-only row arrays with spare capacity (the volume's corners, the voxel index).

``torch.cat([a, new])`` copies all of ``a`` on every append: for arrays that grow by a few
thousand rows per frame to hundreds of thousands of rows, that copy is a cost per frame that
grows with the scan. :func:`append_rows` writes the new rows into the spare rows of a larger
backing tensor instead and returns a prefix view of it, growing the backing tensor
geometrically (amortised O(new rows) per append). The values are the concatenation's, bit for bit.

A prefix view aliases its backing tensor: in-place writes to existing rows are seen by every
earlier view. A tensor that is not the prefix of the given backing tensor (replaced, loaded,
moved to another device) simply gets a new one.
"""

from __future__ import annotations

from torch import Tensor

__all__ = ["append_rows", "is_prefix", "compact"]

GROWTH = 1.5
"""Capacity factor of a new backing tensor over the rows it must hold."""

MIN_ROWS = 1024
"""Smallest capacity of a backing tensor."""


def is_prefix(view: Tensor, store: Tensor | None) -> bool:
    """Whether ``view`` is ``store[:len(view)]`` (same memory, dtype, device and row shape)."""
    return (store is not None and view.device == store.device and view.dtype == store.dtype
            and view.shape[1:] == store.shape[1:] and view.shape[0] <= store.shape[0]
            and view.is_contiguous() and store.is_contiguous()
            and view.data_ptr() == store.data_ptr())


def append_rows(store: Tensor | None, current: Tensor, new: Tensor) -> tuple[Tensor, Tensor]:
    """``torch.cat([current, new])`` as a prefix view of a backing tensor.

    Args:
        store: the backing tensor ``current`` was returned as a view of, or None.
        current: (N, ...) the rows so far.
        new: (M, ...) rows to append (converted to ``current``'s dtype and device).
    Returns:
        (the backing tensor, the (N + M, ...) view of its first rows). The write does not bump
        the autograd version counter of earlier views (like a concatenation, which leaves them
        untouched).
    """
    n, m = current.shape[0], new.shape[0]
    if m == 0:
        return store if store is not None else current, current
    if not is_prefix(current, store) or store is None or store.shape[0] < n + m:
        cap = max(int((n + m) * GROWTH), MIN_ROWS)
        grown = current.new_empty((cap,) + tuple(current.shape[1:]))
        grown.data[:n].copy_(current.detach())
        store = grown
    store.data[n:n + m].copy_(new.detach())
    return store, store[:n + m]


def compact(t: Tensor) -> Tensor:
    """``t`` itself, or a copy of it when it is a view into a larger tensor (so that saving it
    writes its rows only, not the backing tensor's spare rows)."""
    if t.untyped_storage().nbytes() > t.numel() * t.element_size():
        return t.clone()
    return t
