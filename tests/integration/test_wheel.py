"""The wheel: built from the project's files, installed into a fresh venv outside the checkout, it
carries its recipes, weights and kernels and runs the whole chain on a tiny generated scene.

Offline and cheap: ``pip wheel --no-build-isolation`` with the running environment's setuptools,
a venv without pip (pip is run from this environment with ``--python``), the wheel installed with
``--no-deps``, and the heavy dependencies (torch, open3d, ...) taken from this environment's
site-packages through a ``.pth`` line (which puts the folder on the path but runs none of its own
``.pth`` files, so the editable install of the checkout stays out). Nothing runs with the checkout
as working directory or on ``PYTHONPATH``.
"""

import json
import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

from tests.conftest import REPO

TINY = ["mapping.iters_first=10", "mapping.iters=2", "tracking.iters=2", "tracking.pixels=64",
        "mapping.pixels=128", "pixeldb.per_frame=300", "slam.checkpoint.every=100",
        "refine.iters=2", "refine.pixels=128", "refine.eval_pixels=32", "texture.size=128",
        "texture.max_faces=1000"]


def _run(args, cwd: Path, env: dict) -> subprocess.CompletedProcess:
    proc = subprocess.run([str(a) for a in args], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 0, f"{args}\n{proc.stdout}\n{proc.stderr}"
    return proc


def _build_wheel(tmp: Path, env: dict) -> Path:
    """A wheel built from a copy of the project's files (the build writes nothing in the
    checkout)."""
    src = tmp / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(REPO / name, src / name)
    for pkg in ("pipeline", "spslam"):
        shutil.copytree(REPO / pkg, src / pkg,
                        ignore=shutil.ignore_patterns("__pycache__", "*.egg-info"))
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--no-index",
          "-q", "-w", tmp / "dist", src], tmp, env)
    (wheel,) = (tmp / "dist").glob("spslam_pipeline-*.whl")
    return wheel


def _venv_with(wheel: Path, tmp: Path, env: dict) -> Path:
    venv = tmp / "venv"
    _run([sys.executable, "-m", "venv", "--without-pip", venv], tmp, env)
    python = venv / "bin" / "python"
    _run([sys.executable, "-m", "pip", "--python", python, "install", "--no-deps", "--no-index",
          "-q", wheel], tmp, env)
    site = Path(_run([python, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                     tmp, env).stdout.strip())
    (site / "dependencies.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    return venv


def test_wheel_installs_and_runs_outside_the_checkout(tmp_path):
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env["SPSLAM_NO_PROGRESS"] = "1"
    wheel = _build_wheel(tmp_path, env)
    names = set(zipfile.ZipFile(wheel).namelist())
    assert {"pipeline/recipes/base.yaml", "pipeline/recipes/synthetic.yaml",
            "pipeline/recipes/pretrain/encoder.yaml", "spslam/weights/point_encoder.pt",
            "spslam/weights/point_encoder.json", "spslam/native/kernels.c"} <= names

    venv = _venv_with(wheel, tmp_path, env)
    work = tmp_path / "work"
    work.mkdir()
    where = _run([venv / "bin" / "python", "-c",
                  "import pipeline, spslam; print(pipeline.__file__); print(spslam.__file__)"],
                 work, env).stdout.split()
    assert all(Path(p).is_relative_to(venv) for p in where), where

    cli = venv / "bin" / "spslam-pipeline"
    _run([cli, "synth", "scene", "--frames", "4", "--width", "48", "--height", "36"], work, env)
    sets = [a for s in TINY for a in ("--set", s)]
    _run([cli, "run", "scene", "ws", "--recipe", "synthetic", "--gt-mesh", "scene/mesh.ply",
          *sets], work, env)
    stages = json.loads((work / "ws" / "manifest.json").read_text())["stages"]
    assert {s: r["status"] for s, r in stages.items()} == dict.fromkeys(
        ("ingest", "slam", "refine", "mesh", "texture", "eval"), "done")
    assert json.loads((work / "ws" / "eval" / "metrics.json").read_text())["ate"]["matched"] == 4
    _run([venv / "bin" / "python", "-c", "from pipeline.recipes import load_pretrain_recipe; "
          "load_pretrain_recipe()"], work, env)
