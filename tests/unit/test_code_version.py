"""Code versions: each stage's key covers the code it runs, and only that (on copies of the
source tree, never the real one)."""

from pathlib import Path

import pytest

from pipeline import code_version as cv
from pipeline.workspace import Workspace
from tests.helpers import copy_sources

STAGES = tuple(cv.STAGE_MODULES)


def _versions(root: Path) -> dict[str, str]:
    return {s: cv.code_version(s, root) for s in STAGES}


@pytest.fixture(scope="module")
def real_versions():
    return _versions(cv.PROJECT_ROOT)


def test_a_copy_of_the_tree_has_the_same_versions(tmp_path, real_versions):
    root = copy_sources(tmp_path)
    assert _versions(root) == real_versions
    assert cv.code_version(None, root) == cv.code_version()
    assert len(set(real_versions.values())) == len(STAGES)


def test_report_edit_reruns_only_the_stages_that_import_report(tmp_path, real_versions):
    root = copy_sources(tmp_path, edit="pipeline/report/report.py")
    new = _versions(root)
    assert {s for s in STAGES if new[s] != real_versions[s]} == {"refine", "texture", "eval"}
    assert cv.code_version(None, root) != cv.code_version()


@pytest.mark.parametrize("rel", ["spslam/render.py", "spslam/native/kernels.c"])
def test_method_edit_reruns_every_model_stage(tmp_path, real_versions, rel):
    new = _versions(copy_sources(tmp_path, edit=rel))
    assert {s for s in STAGES if new[s] != real_versions[s]} == set(cv.MODEL_STAGES)


def test_stage_sources_follow_imports():
    rel = {s: {p.relative_to(cv.PROJECT_ROOT).as_posix() for p in cv.stage_sources(s)}
           for s in STAGES}
    assert "pipeline/stages/slam.py" in rel["slam"]
    assert "pipeline/report/report.py" not in rel["slam"]
    assert "pipeline/stages/refine.py" not in rel["slam"]
    assert {"pipeline/__init__.py", "pipeline/stages/__init__.py", "pipeline/workspace.py",
            "spslam/native/kernels.c", "spslam/render.py"} <= rel["slam"]
    assert "spslam/render.py" not in rel["ingest"] and "spslam/config.py" in rel["ingest"]
    assert "pipeline/sources/tum.py" in rel["ingest"]       # through pipeline.sources' __init__
    with pytest.raises(ValueError, match="unknown stage"):
        cv.stage_sources("nope")


def test_relative_and_function_level_imports_are_followed(tmp_path):
    pkg = tmp_path / "pipeline"
    (pkg / "stages").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "stages" / "__init__.py").write_text("")
    (pkg / "stages" / "slam.py").write_text("from . import helper\n\ndef f():\n"
                                            "    from ..late import g\n    import numpy\n")
    (pkg / "stages" / "helper.py").write_text("from pipeline import other\n")
    for name in ("late", "other", "unused"):
        (pkg / f"{name}.py").write_text("")
    got = {p.relative_to(tmp_path).as_posix()
           for p in cv.module_closure("pipeline.stages.slam", tmp_path)}
    assert got == {"pipeline/__init__.py", "pipeline/stages/__init__.py",
                   "pipeline/stages/slam.py", "pipeline/stages/helper.py", "pipeline/late.py",
                   "pipeline/other.py"}


def _trajectory(tmp, key):
    (tmp / "trajectory.txt").write_text("1")


def test_stage_key_follows_the_stage_code(tmp_path, monkeypatch):
    """A done slam record stays current after a report.py edit and reruns after render.py's."""
    ws = Workspace(tmp_path / "ws")
    quiet = {"log": lambda m: None}
    assert not ws.run_stage("slam", {"a": 1}, {}, _trajectory, **quiet).skipped
    edited = copy_sources(tmp_path / "a", "pipeline/report/report.py")
    monkeypatch.setattr(cv, "PROJECT_ROOT", edited)
    assert ws.run_stage("slam", {"a": 1}, {}, _trajectory, **quiet).skipped
    assert ws.record("slam")["status"] == "done"
    monkeypatch.setattr(cv, "PROJECT_ROOT", copy_sources(tmp_path / "b", "spslam/render.py"))
    out = ws.run_stage("slam", {"a": 1}, {}, _trajectory, **quiet)
    assert not out.skipped and ws.record("slam")["code"] == cv.code_version("slam")
