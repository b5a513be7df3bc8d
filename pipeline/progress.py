"""Progress display for long work: a tqdm bar on stderr (frames, rate, ETA)."""

from __future__ import annotations

import os
import sys

from tqdm import tqdm


def progress_bar(total: int | None, desc: str, unit: str = "it") -> tqdm:
    """A progress bar; silent when SPSLAM_NO_PROGRESS is set or stderr is not a terminal and
    SPSLAM_PROGRESS is not set (keeps batch logs readable)."""
    enabled = not os.environ.get("SPSLAM_NO_PROGRESS") and (
        sys.stderr.isatty() or bool(os.environ.get("SPSLAM_PROGRESS")))
    return tqdm(total=total, desc=desc, unit=unit, disable=not enabled, file=sys.stderr,
                dynamic_ncols=True, mininterval=0.5)


def stage_logger(path, echo=True):
    """A ``log(msg)`` callable that prints ``msg`` and appends it, timestamped, to ``path``. The
    line is printed above any live progress bar (which is redrawn after it), not through it."""
    import time
    from pathlib import Path

    path = Path(path)

    def log(msg: str) -> None:
        if echo:
            with tqdm.external_write_mode():
                print(msg, flush=True)
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, "a") as f:
            f.write(f"{time.strftime('%Y-%m-%d %H:%M:%S')} {msg}\n")

    return log
