"""A thread pool that grows to the number of workers asked for (the fused kernels' point ranges,
the ray groups): one per use, since a ray group's thread may itself split a kernel's work."""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor

__all__ = ["GrowingPool"]


class GrowingPool:
    """``get(n)``: an executor with at least ``n`` workers, replaced (the old one shut down once
    its tasks end) when a larger one is asked for."""

    def __init__(self, name: str):
        self.name = name
        self._pool: ThreadPoolExecutor | None = None
        self._size = 0
        self._lock = threading.Lock()

    def get(self, n: int) -> ThreadPoolExecutor:
        with self._lock:
            if self._pool is None or self._size < n:
                if self._pool is not None:
                    self._pool.shutdown(wait=False)
                self._pool = ThreadPoolExecutor(max_workers=n, thread_name_prefix=self.name)
                self._size = n
            return self._pool
