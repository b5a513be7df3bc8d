"""Shared test helpers: tiny generated scenes and CLI invocation."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from pipeline.cli import main

_CACHE: dict = {}
"""Generated scenes by (frames, width, height, noise); ``root``: the session's folder for them,
set from ``tmp_path_factory`` by the ``scene_cache`` fixture in conftest.py."""


def tiny_scene(tmp_path: Path, frames: int = 4, width: int = 64, height: int = 48,
               noise: bool = False, name: str = "scene") -> Path:
    """A copy of a small generated TUM-layout scene (generated once per session)."""
    from pipeline.synth.synth import SynthOptions, generate

    key = (frames, width, height, noise)
    if key not in _CACHE:
        base = _CACHE["root"] / f"scene-{frames}-{width}-{height}-{noise}"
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


_KILL_DRIVER = """
import importlib, os, signal, sys

target, calls, args = sys.argv[1], int(sys.argv[2]), sys.argv[3:]
module_name, _, attr = target.partition(":")
owner = importlib.import_module(module_name)
*path, name = attr.split(".")
for part in path:
    owner = getattr(owner, part)
real = getattr(owner, name)
count = [0]

def hooked(*a, **k):
    out = real(*a, **k)
    count[0] += 1
    if count[0] == calls:
        os.kill(os.getpid(), signal.SIGKILL)
    return out

setattr(owner, name, hooked)
for key, mod in list(sys.modules.items()):  # the name bound by an earlier import
    if key.split(".")[0] in ("pipeline", "spslam") and getattr(mod, name, None) is real:
        setattr(mod, name, hooked)
from pipeline.cli import main
main(args)
"""


def kill_cli_after(args, target: str, calls: int = 1, timeout: float = 300.0) -> None:
    """Run ``spslam-pipeline ARGS`` in a subprocess that SIGKILLs itself as soon as the
    ``calls``-th call of ``target`` (``"module:function"`` or ``"module:Class.method"``) has
    returned: a kill -9 at a known point of the work, whatever the load of the machine.
    AssertionError when the process ended otherwise (finished, or failed)."""
    import os
    import signal
    import subprocess
    import sys

    env = dict(os.environ, SPSLAM_NO_PROGRESS="1")
    proc = subprocess.run([sys.executable, "-c", _KILL_DRIVER, target, str(calls),
                           *map(str, args)], env=env, stdout=subprocess.DEVNULL,
                          stderr=subprocess.PIPE, text=True, timeout=timeout)
    assert proc.returncode == -signal.SIGKILL, (
        f"{args}: exit code {proc.returncode} before call {calls} of {target}: "
        f"{proc.stderr[-2000:]}")
