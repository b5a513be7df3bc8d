"""Shared test helpers: tiny generated scenes and CLI invocation."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from pipeline.cli import main

_CACHE: dict = {}


def tiny_scene(tmp_path: Path, frames: int = 4, width: int = 64, height: int = 48,
               noise: bool = False, name: str = "scene") -> Path:
    """A copy of a small generated TUM-layout scene (generated once per session)."""
    from pipeline.synth import SynthOptions, generate

    key = (frames, width, height, noise)
    if key not in _CACHE:
        base = Path(tmp_path.parent.parent) / f"scene-cache-{frames}-{width}-{height}-{noise}"
        if not base.exists():
            generate(base, SynthOptions(frames=frames, width=width, height=height, noise=noise))
        _CACHE[key] = base
    dst = tmp_path / name
    shutil.copytree(_CACHE[key], dst)
    return dst


def copy_sources(dest: Path, edit: str | None = None) -> Path:
    """A copy of the ``pipeline`` and ``spslam`` sources under ``dest`` (for code-version tests,
    which never touch the real tree), with a comment appended to the file ``edit`` (relative)."""
    from pipeline.code_version import PACKAGES, PROJECT_ROOT

    for pkg in PACKAGES:
        shutil.copytree(PROJECT_ROOT / pkg, dest / pkg,
                        ignore=shutil.ignore_patterns("__pycache__", "weights"))
    if edit is not None:
        path = dest / edit
        comment = "/* an edit */" if path.suffix == ".c" else "# an edit"
        path.write_text(path.read_text() + f"\n{comment}\n")
    return dest


def run_cli(capsys, *args) -> tuple[int, str, str]:
    """Run ``spslam-pipeline ARGS`` in-process; return (exit code, stdout, stderr)."""
    code = 0
    try:
        main([str(a) for a in args])
    except SystemExit as e:
        code = int(e.code or 0)
    out = capsys.readouterr()
    return code, out.out, out.err


def assert_one_line_error(code: int, err: str, *needles: str) -> None:
    assert code == 2, f"exit code {code}, stderr: {err}"
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, f"expected one error line, got: {err!r}"
    assert "Traceback" not in err
    for n in needles:
        assert n in lines[0], f"{n!r} not in {lines[0]!r}"


def skip_unless(cond: bool, reason: str) -> None:
    if not cond:
        pytest.skip(reason)


def kill_cli_when(args, ready, timeout: float = 120.0) -> bool:
    """Start ``spslam-pipeline ARGS`` in a subprocess and SIGKILL it as soon as ``ready()`` is
    true. Returns True when it was killed, False when it ended first."""
    import os
    import signal
    import subprocess
    import sys
    import time

    env = dict(os.environ, SPSLAM_NO_PROGRESS="1")
    proc = subprocess.Popen([sys.executable, "-m", "pipeline.cli", *map(str, args)], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline, killed = time.time() + timeout, False
    while time.time() < deadline and proc.poll() is None:
        if ready():
            proc.send_signal(signal.SIGKILL)
            killed = True
            break
        time.sleep(0.005)
    proc.wait()
    return killed
