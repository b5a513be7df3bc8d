"""The loss and gradients of a ray batch computed as fixed groups of rays, concurrently.

Tracking and mapping losses are means over rays of per-ray terms (:mod:`spslam.losses`), and
rays are rendered independently, so the loss of a batch is the sum over contiguous groups of
``(n_g / n) * loss(group)`` and its gradient the sum of the groups' gradients. Each group's
forward and backward pass runs in its own thread (torch releases the GIL inside operations and
the autograd engine runs a CPU graph on the calling thread), with one torch thread each: on two
cores the SLAM loop's small operations use the second core this way, where torch's intra-op
threads left it idle (one and two torch threads measured the same).

**Determinism.** The groups are fixed by ``slam.ray_groups``, not by the machine: with two or more
every group is computed with one torch thread, the gradients are summed in group order and
written to ``.grad``, so the same inputs give the same bits whatever the thread count. The values
equal the one-group computation up to float summation order. One group is the plain computation
with torch's own threads (``slam.threads``).
"""

from __future__ import annotations

import time
from typing import Callable, Sequence

import torch
from torch import Tensor

from .threads import GrowingPool
from .timing import NULL_TIMERS, Timers

__all__ = ["grouped_backward"]

_pool = GrowingPool("spslam-rays")


def _bounds(n: int, groups: int) -> list[tuple[int, int]]:
    k = max(1, min(groups, n))
    return [(n * i // k, n * (i + 1) // k) for i in range(k)]


def grouped_backward(n_rays: int, groups: int, loss_fn: Callable[[int, int], Tensor],
                     params: Sequence[Tensor], timers: Timers = NULL_TIMERS,
                     prefix: str = "map", backward: bool = True) -> Tensor:
    """Loss of ``n_rays`` rays as the weighted sum of ``loss_fn(lo, hi)`` (the mean loss of rays
    ``lo:hi``) over ``groups`` contiguous groups, and its gradient w.r.t. ``params`` written to
    their ``.grad`` (replacing it; zeros for a parameter the loss does not reach). With
    ``backward=False`` only the loss, computed without a graph (the same value).

    The forward and backward wall time go to ``timers`` as ``<prefix>_forward`` and
    ``<prefix>_backward`` (the section's wall time split in the proportion of the groups' own
    forward and backward times).

    Returns:
        the loss (a detached scalar).
    """
    parts = _bounds(n_rays, groups)
    params = list(params)

    def work(span: tuple[int, int]):
        lo, hi = span
        t0 = time.perf_counter()
        with torch.set_grad_enabled(backward and torch.is_grad_enabled()):
            loss = loss_fn(lo, hi) * ((hi - lo) / n_rays)
        t1 = time.perf_counter()
        grads = torch.autograd.grad(loss, params, allow_unused=True) if params and backward \
            else ()
        return loss.detach(), grads, t1 - t0, time.perf_counter() - t1

    threads = torch.get_num_threads()
    t0 = time.perf_counter()
    if len(parts) == 1:  # the plain computation, with torch's threads
        results = [work(parts[0])]
    else:
        torch.set_num_threads(1)
        try:
            if threads == 1 or any(p.device.type != "cpu" for p in params):
                results = [work(p) for p in parts]
            else:
                results = list(_pool.get(min(len(parts), threads)).map(work, parts))
        finally:
            torch.set_num_threads(threads)
    wall = time.perf_counter() - t0
    fwd, bwd = sum(r[2] for r in results), sum(r[3] for r in results)
    timers.add(f"{prefix}_forward", wall * fwd / max(fwd + bwd, 1e-12))
    timers.add(f"{prefix}_backward", wall * bwd / max(fwd + bwd, 1e-12))
    total = results[0][0]
    for r in results[1:]:
        total = total + r[0]
    if not backward:
        return total
    for i, p in enumerate(params):
        g = None
        for r in results:
            gi = r[1][i]
            if gi is not None:  # summed in group order
                g = gi if g is None else g + gi
        p.grad = torch.zeros_like(p) if g is None else g
    return total
