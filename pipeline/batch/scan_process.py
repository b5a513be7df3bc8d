"""One scan's stage range in a child process: ``python -m pipeline.cli run SRC WS --from A --to B``.

A batch task runs on a Dask worker thread. Native libraries that misbehave off the main thread
(pymeshlab's cleaning corrupts the heap there), torch's per-process settings (threads,
determinism) and the memory a scan leaves behind make a worker thread the wrong place for a
scan's stages. So the task starts the same entry point as ``spslam-pipeline run`` in a child
process, waits for it, and turns its end into data:

- exit 0: done;
- a non-zero exit or a signal: the scan failed, with its exit status (negative: the signal), the
  ``error: ...`` line the CLI printed (or a description of the signal) and the tail of its output.

The child's stdout and stderr are appended to ``WS/logs/batch.log``. The child imports the same
``pipeline`` package as the worker (its folder leads ``PYTHONPATH``) and, on Linux, is killed when
the worker process dies, so no orphan keeps the workspace locked.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

TAIL_LINES = 20


@dataclass(frozen=True)
class ChildResult:
    """How a scan's child process ended."""

    exit_status: int          # 0 ok; > 0 exit code; < 0 the signal that killed it
    error: str                # one line; "" when exit_status == 0
    log_tail: tuple[str, ...]  # the last lines the child printed


def run_command(source: str, ws: Path, start: str, stop: str, recipe: str,
                overrides: tuple[str, ...] = (), gt_traj: str | None = None,
                gt_mesh: str | None = None) -> list[str]:
    """The ``run`` command line for one scan's stage range."""
    cmd = [sys.executable, "-m", "pipeline.cli", "run", source, str(ws), "--from", start,
           "--to", stop, "--recipe", recipe]
    for s in overrides:
        cmd += ["--set", s]
    for flag, path in (("--gt-traj", gt_traj), ("--gt-mesh", gt_mesh)):
        if path:
            cmd += [flag, path]
    return cmd


def _child_env() -> dict:
    root = str(Path(__file__).resolve().parents[1])  # the folder holding this `pipeline`
    path = [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]
    return dict(os.environ, PYTHONPATH=os.pathsep.join([root] + [p for p in path if p != root]),
                SPSLAM_NO_PROGRESS="1")


def _prctl():
    """libc's prctl, loaded here (not in the forked child, where loading could deadlock)."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        import ctypes

        return ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return None


_PRCTL = _prctl()
_PR_SET_PDEATHSIG = 1


def _die_with_parent() -> None:
    _PRCTL(_PR_SET_PDEATHSIG, int(signal.SIGKILL))


def describe_exit(status: int) -> str:
    """``exit status 2`` or ``killed by signal 6 (SIGABRT)``."""
    if status >= 0:
        return f"exit status {status}"
    try:
        name = signal.Signals(-status).name
    except ValueError:
        name = "unknown signal"
    return f"killed by signal {-status} ({name})"


def _error_line(status: int, tail: list[str]) -> str:
    """The CLI's one-line ``error: ...`` (or a traceback's last line) with how the child ended."""
    errors = [ln[len("error: "):] for ln in tail if ln.startswith("error: ")]
    if errors:
        return errors[-1]
    last = tail[-1] if tail and status > 0 else ""
    return f"{describe_exit(status)}: {last}" if last else describe_exit(status)


def run_child(cmd: list[str], log: Path) -> ChildResult:
    """Run ``cmd`` with its output appended to ``log``; how it ended, with the output's tail."""
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "ab") as f:
        f.write(f"{time.strftime('%Y-%m-%d %H:%M:%S')} batch: {' '.join(cmd[2:])}\n".encode())
        f.flush()
        offset = f.tell()
        proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=f, stderr=subprocess.STDOUT,
                                env=_child_env(), preexec_fn=_die_with_parent if _PRCTL else None)
        try:
            status = proc.wait()
        except BaseException:  # the task is interrupted: the child goes with it
            proc.kill()
            proc.wait()
            raise
    with open(log, "rb") as f:
        f.seek(offset)
        lines = [ln.rstrip() for ln in f.read().decode(errors="replace").splitlines()]
    tail = [ln for ln in lines if ln.strip()][-TAIL_LINES:]
    if status != 0:
        with open(log, "a") as f:
            f.write(f"{time.strftime('%Y-%m-%d %H:%M:%S')} batch: {describe_exit(status)}\n")
    return ChildResult(status, "" if status == 0 else _error_line(status, tail), tuple(tail))
