"""``spslam-pipeline verify ARCHIVE --rerun DIR``: re-execute an archived scan and compare.

The rerun does not re-ingest: the raw recording is not in the archive, and the archived MCAP is
exactly the input the archived slam stage read. It is installed as DIR's done ``ingest`` stage
(through :meth:`Workspace.run_stage`, so the manifest records it like any stage, with the same
output hashes), the archived config becomes DIR's config, and :func:`run_chain` runs the stages
after ingest up to the last archived one. With the same code version the rerun's stage keys are
the archived ones.

The trajectory of the last archived stage that has one is compared bitwise (the file's bytes)
when the config is deterministic on the CPU (``slam.deterministic`` and ``device: cpu``);
otherwise every pose's 4x4 entries must agree within :data:`POSE_TOL` (metres for translation).
Metrics are compared exactly in the bitwise case, else within :data:`METRIC_REL_TOL` relative.
"""

from __future__ import annotations

import json
import math
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from pipeline.archive.archive import CONFIG, MANIFEST, done_stages, verify_archive
from pipeline.archive.archive_io import MAX_MEMBER_BYTES, extract
from pipeline.code_version import code_version
from pipeline.errors import ArchiveError
from pipeline.io.trajectory import read_tum
from pipeline.recipes import load_saved
from pipeline.runner import run_chain
from pipeline.workspace import ARTIFACTS, Workspace, atomic_write_text

POSE_TOL = 1e-3
METRIC_REL_TOL = 0.05
METRICS = (("ate", "rmse"), ("rpe", "trans_rmse"), ("reconstruction", "f1_pct"),
           ("reconstruction", "accuracy_cm"), ("reconstruction", "completion_cm"),
           ("rendering", "depth_l1_cm"), ("rendering", "psnr_db"))


@dataclass(frozen=True)
class Comparison:
    what: str
    archived: str
    rerun: str
    ok: bool


def _trajectory_stage(stages: list[str]) -> str | None:
    with_traj = [s for s in stages if "trajectory" in ARTIFACTS.get(s, {})]
    return with_traj[-1] if with_traj else None


def _install_ingest(archive: Path, ws: Workspace, manifest: dict, max_bytes: int) -> None:
    rec = manifest["stages"]["ingest"]
    staging = ws.root / ".archive-ingest"
    files = extract(archive, staging, {f"ingest/{r}" for r in rec["outputs"]}, max_bytes)

    def body(tmp: Path, key: str) -> dict:
        for name, path in files.items():
            target = tmp / name.split("/", 1)[1]
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.move(path, target)
        return {**rec.get("result", {}), "installed_from": str(archive)}

    scan = rec["outputs"][ARTIFACTS["ingest"]["scan"]]
    try:
        ws.run_stage("ingest", {"archive": archive.name}, {"scan": scan}, body, log=lambda m: None)
    finally:
        shutil.rmtree(staging, ignore_errors=True)


def compare_trajectories(archived: Path, rerun: Path, bitwise: bool) -> Comparison:
    if bitwise:
        same = archived.read_bytes() == rerun.read_bytes()
        return Comparison("trajectory", "bytes", "bitwise equal" if same else "differs", same)
    (ta, pa), (tb, pb) = read_tum(archived), read_tum(rerun)
    if len(ta) != len(tb) or not np.array_equal(ta, tb):
        return Comparison("trajectory", f"{len(ta)} poses", f"{len(tb)} poses (timestamps "
                          "differ)", False)
    err = float(np.abs(pa - pb).max())
    return Comparison("trajectory", f"{len(ta)} poses", f"max |dT| {err:.2e} (tol {POSE_TOL})",
                      err <= POSE_TOL)


def compare_metrics(archived: dict, rerun: dict, exact: bool) -> list[Comparison]:
    out = []
    for section, key in METRICS:
        a = (archived.get(section) or {}).get(key)
        b = (rerun.get(section) or {}).get(key)
        if a is None and b is None:
            continue
        ok = a is not None and b is not None and (
            a == b if exact else math.isclose(a, b, rel_tol=METRIC_REL_TOL, abs_tol=1e-9))
        out.append(Comparison(f"{section}.{key}", f"{a}", f"{b}", ok))
    return out


def _compare(archive: Path, ws: Workspace, stages: list[str], cfg, max_bytes: int
             ) -> list[Comparison]:
    exact = cfg.slam.deterministic and cfg.device == "cpu"
    traj_stage = _trajectory_stage(stages)
    wanted = {f"{traj_stage}/{ARTIFACTS[traj_stage]['trajectory']}"} if traj_stage else set()
    if "eval" in stages:
        wanted.add(f"eval/{ARTIFACTS['eval']['metrics']}")
    out = []
    with tempfile.TemporaryDirectory(prefix="spslam-verify-") as tmp:
        files = extract(archive, Path(tmp), wanted, max_bytes)
        if traj_stage:
            name = f"{traj_stage}/{ARTIFACTS[traj_stage]['trajectory']}"
            out.append(compare_trajectories(files[name], ws.artifact(traj_stage, "trajectory"),
                                            exact))
        if "eval" in stages:
            archived = json.loads(files[f"eval/{ARTIFACTS['eval']['metrics']}"].read_text())
            rerun = json.loads(ws.artifact("eval", "metrics").read_text())
            out += compare_metrics(archived, rerun, exact)
    return out


def rerun_archive(archive: Path, dest: Path, max_bytes: int = MAX_MEMBER_BYTES,
                  echo: Callable[[str], None] = print) -> list[Comparison]:
    """Verify ``archive``, re-execute it in the new workspace ``dest`` and compare the results.

    Prints the comparison; an ArchiveError when something is not reproduced."""
    archive, dest = Path(archive), Path(dest)
    info = verify_archive(archive, max_bytes)
    if dest.exists() and any(dest.iterdir()):
        raise ArchiveError(f"{dest}: the --rerun folder must be new or empty")
    with tempfile.TemporaryDirectory(prefix="spslam-verify-") as tmp:
        files = extract(archive, Path(tmp), {MANIFEST, CONFIG}, max_bytes)
        manifest = json.loads(files[MANIFEST].read_text())
        config_text = files[CONFIG].read_text()
    ws = Workspace(dest)
    with ws.lock():
        _install_ingest(archive, ws, manifest, max_bytes)
        atomic_write_text(ws.config_path, config_text)
        cfg = load_saved(ws.config_path)
        stages = done_stages(manifest)
        if info.versions.get("code_version") != code_version():
            echo(f"verify: archived with code {info.versions.get('code_version')}, rerun with "
                 f"{code_version()}: differences may come from the code")
        later = [s for s in stages if s != "ingest"]
        if later:
            run_chain(ws, cfg, start=later[0], stop=later[-1], echo=echo)
    comps = _compare(archive, ws, stages, cfg, max_bytes)
    for c in comps:
        echo(f"verify: {c.what:<28} archived {c.archived:<24} rerun {c.rerun:<28} "
             f"{'ok' if c.ok else 'MISMATCH'}")
    bad = [c.what for c in comps if not c.ok]
    if bad:
        raise ArchiveError(f"{archive}: the rerun in {dest} does not reproduce {', '.join(bad)}")
    return comps
