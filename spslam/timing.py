"""Wall time per named section of the SLAM loop (the profile in the slam stage's summary and
``make bench``).

Sections are nested freely and only add ``perf_counter`` calls: on the CPU the time is the
work's. On CUDA the kernels run asynchronously, so a section measures launching them, except
where the code waits for the device (a loss read back to the host); the fps and ms per
iteration of the stage summary are the numbers to compare there.
"""

from __future__ import annotations

import contextlib
import time

__all__ = ["Timers", "NULL_TIMERS", "SECTIONS"]

SECTIONS = ("encode", "pixeldb", "odometry", "track_forward", "track_backward", "track_optimiser",
            "map_sample", "map_forward", "map_backward", "map_optimiser", "selection",
            "health", "checkpoint_io")
"""The sections the loop records, in the order reports list them."""


class Timers:
    """Accumulated seconds and calls per section name; a state dict of plain data (so a
    resumed run goes on adding to the totals it had)."""

    def __init__(self, enabled: bool = True):
        self.enabled = enabled
        self.seconds: dict[str, float] = {}
        self.calls: dict[str, int] = {}

    @contextlib.contextmanager
    def section(self, name: str):
        """Time the block under ``name``."""
        if not self.enabled:
            yield
            return
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.add(name, time.perf_counter() - t0)

    def add(self, name: str, seconds: float) -> None:
        """Add ``seconds`` (one call) to the section ``name``."""
        if self.enabled:
            self.seconds[name] = self.seconds.get(name, 0.0) + seconds
            self.calls[name] = self.calls.get(name, 0) + 1

    def summary(self, frames: int) -> dict[str, dict]:
        """Per section: total seconds, calls and milliseconds per frame (known sections first)."""
        names = [n for n in SECTIONS if n in self.seconds]
        names += sorted(n for n in self.seconds if n not in SECTIONS)
        return {n: {"s": round(self.seconds[n], 3), "calls": self.calls[n],
                    "ms_per_frame": round(1e3 * self.seconds[n] / max(frames, 1), 2)}
                for n in names}

    def state_dict(self) -> dict:
        return {"seconds": dict(self.seconds), "calls": dict(self.calls)}

    def load_state_dict(self, state: dict) -> None:
        self.seconds = {str(k): float(v) for k, v in state.get("seconds", {}).items()}
        self.calls = {str(k): int(v) for k, v in state.get("calls", {}).items()}


NULL_TIMERS = Timers(enabled=False)
"""Records nothing: the default of the functions that take ``timers``."""
