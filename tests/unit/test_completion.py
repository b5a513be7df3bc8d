"""Shell completion (Click's, documented in the README): the script generates for bash, zsh and
fish, and completes command names and choices."""

import os
import subprocess
import sys

import pytest

from tests.conftest import REPO


def _complete(env: dict) -> str:
    full = {**os.environ, "PYTHONPATH": str(REPO), **env}
    res = subprocess.run([sys.executable, "-m", "pipeline.cli"], env=full, capture_output=True,
                         text=True, timeout=120, cwd=REPO)
    assert res.returncode == 0, res.stderr
    return res.stdout


@pytest.mark.parametrize("shell, marker", [("bash", "complete -o nosort -F"),
                                           ("zsh", "compdef"), ("fish", "complete --no-files")])
def test_completion_script_generates(shell, marker):
    out = _complete({"_SPSLAM_PIPELINE_COMPLETE": f"{shell}_source"})
    assert marker in out and "_SPSLAM_PIPELINE_COMPLETE" in out


def test_completion_completes_commands_and_choices():
    out = _complete({"_SPSLAM_PIPELINE_COMPLETE": "bash_complete",
                     "COMP_WORDS": "spslam-pipeline ex", "COMP_CWORD": "1"})
    assert out.split() == ["plain,export"]
    out = _complete({"_SPSLAM_PIPELINE_COMPLETE": "bash_complete",
                     "COMP_WORDS": "spslam-pipeline export ws --format ", "COMP_CWORD": "4"})
    assert out.split() == [f"plain,{f}" for f in ("colmap", "nerfstudio", "open3d", "ply")]
