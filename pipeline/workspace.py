"""The workspace: one folder per scan, its artifact paths, manifest, lock and atomic stage runs.

Every artifact path is defined here and nowhere else. Layout::

    WS/
      manifest.json            the truth: one record per stage (key, status, hashes, timings)
      config.yaml              the resolved config of the latest run
      .lock                    held (flock) while a stage runs
      logs/<stage>.log         the stage's log (and logs/export.log, ``export``'s)
      ingest/scan.mcap         input frames, calibration, ground truth (Foxglove schemas)
      ingest/provenance.json   resolved config, package versions, input hashes, code version
      slam/ ...                later stages, one folder each
      checkpoints/<stage>/<key>/   in-stage checkpoints of long stages (survive a crash)
      export/<format>/         ``export``'s outputs (not a stage: no manifest record)

A stage writes into ``WS/.tmp-<stage>-<pid>/`` and renames it into place; only then is it recorded
done in the manifest. A crash leaves the old state or the new one, never a half-written artifact
marked done.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
import resource
import shutil
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping, TypeGuard

from pipeline.code_version import code_version
from pipeline.errors import StageError, WorkspaceLockedError
from spslam.hashing import sha256_file

STAGES = ("ingest", "slam", "refine", "mesh", "texture", "eval")

# Artifact names inside each stage's folder.
ARTIFACTS: dict[str, dict[str, str]] = {
    "ingest": {"scan": "scan.mcap", "provenance": "provenance.json"},
    "slam": {
        "trajectory": "trajectory.txt",
        "model": "model.pt",
        "pixeldb": "pixeldb.pt",
        "stats": "frames.csv",
        "poses_mcap": "poses.mcap",
        "provenance": "provenance.json",
    },
    "refine": {
        "trajectory": "trajectory.txt",
        "model": "model.pt",
        "losses": "losses.json",
        "plot_losses": "losses.png",
        "poses_mcap": "poses.mcap",
        "provenance": "provenance.json",
    },
    "mesh": {
        "raw": "mesh_raw.ply",
        "mesh": "mesh.ply",
        "stats": "mesh_stats.json",
        "provenance": "provenance.json",
    },
    "texture": {
        "glb": "mesh_textured.glb",
        "obj": "mesh_textured.obj",
        "mtl": "mesh_textured.mtl",
        "texture": "texture.png",
        "stats": "texture_stats.json",
        "preview": "preview.png",
        "transform": "mesh_transform.json",
        "provenance": "provenance.json",
    },
    "eval": {
        "metrics": "metrics.json", "report_md": "report.md", "report_html": "report.html",
        "gt_trajectory": "gt_trajectory.txt", "plot_trajectory": "trajectory.png",
        "plot_ate": "ate.png", "plot_tracking": "tracking.png", "plot_mesh": "mesh_accuracy.png",
        "plot_frames": "frames.png",
        "provenance": "provenance.json",
    },
}

MANIFEST_VERSION = 1

_HELD: dict[tuple[str, int], int] = {}
"""(workspace root, thread) -> depth of the workspace locks this process holds."""


def sha256_json(data: Any) -> str:
    """Hex sha256 of canonical JSON (sorted keys)."""
    return hashlib.sha256(json.dumps(data, sort_keys=True, default=str).encode()).hexdigest()


def hash_tree(root: Path) -> dict[str, str]:
    """sha256 of every file under ``root``, keyed by POSIX path relative to it."""
    return {
        p.relative_to(root).as_posix(): sha256_file(p)
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def atomic_write_text(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temp file and ``os.replace``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with open(tmp, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


@dataclass
class StageOutcome:
    """What :meth:`Workspace.run_stage` did."""

    stage: str
    skipped: bool
    key: str
    out_dir: Path
    record: dict


class Workspace:
    """A scan's workspace folder. Paths, manifest, lock and atomic stage execution."""

    def __init__(self, root: str | Path):
        self.root = Path(root)

    # -- paths (the one place) -------------------------------------------------------------
    @property
    def manifest_path(self) -> Path:
        return self.root / "manifest.json"

    @property
    def config_path(self) -> Path:
        return self.root / "config.yaml"

    @property
    def lock_path(self) -> Path:
        return self.root / ".lock"

    def log_path(self, stage: str) -> Path:
        return self.root / "logs" / f"{stage}.log"

    def stage_dir(self, stage: str) -> Path:
        _check_stage(stage)
        return self.root / stage

    def artifact(self, stage: str, name: str) -> Path:
        """Final path of a named artifact, e.g. ``artifact('ingest', 'scan')``."""
        return self.stage_dir(stage) / ARTIFACTS[stage][name]

    def export_dir(self, fmt: str) -> Path:
        """Default output folder of ``export --format fmt``."""
        return self.root / "export" / fmt

    def checkpoint_dir(self, stage: str, key: str) -> Path:
        return self.root / "checkpoints" / stage / key[:16]

    def _tmp_dir(self, stage: str) -> Path:
        return self.root / f".tmp-{stage}-{os.getpid()}"

    # -- manifest ----------------------------------------------------------------------------
    def read_manifest(self) -> dict:
        if not self.manifest_path.exists():
            return {"version": MANIFEST_VERSION, "stages": {}}
        try:
            data = json.loads(self.manifest_path.read_text())
        except (OSError, ValueError) as e:
            raise StageError(f"{self.manifest_path}: unreadable manifest ({e})") from None
        if isinstance(data, dict):
            data.setdefault("stages", {})
        problem = manifest_problem(data)
        if problem:
            raise StageError(f"{self.manifest_path}: damaged manifest: {problem}")
        return data

    def write_manifest(self, data: dict) -> None:
        atomic_write_text(self.manifest_path, json.dumps(data, indent=2, sort_keys=True) + "\n")

    def require_existing(self) -> None:
        """StageError unless this folder is a workspace already (it has a manifest)."""
        if not self.manifest_path.is_file():
            raise StageError(f"{self.root}: not a workspace (no {self.manifest_path.name})")

    def record(self, stage: str) -> dict | None:
        return self.read_manifest()["stages"].get(stage)

    def _update_record(self, stage: str, rec: dict) -> None:
        data = self.read_manifest()
        data["stages"][stage] = rec
        self.write_manifest(data)

    def require_done(self, stage: str) -> dict:
        """The done record of an upstream stage, or a StageError saying what to run."""
        rec = self.record(stage)
        if rec is None or rec.get("status") != "done":
            state = "not run" if rec is None else rec.get("status")
            raise StageError(
                f"{self.root}: stage '{stage}' is {state}; run `spslam-pipeline {stage}` first"
            )
        return rec

    # -- lock ----------------------------------------------------------------------------------
    @contextlib.contextmanager
    def lock(self) -> Iterator[None]:
        """Hold the workspace's exclusive lock, or fail at once with WorkspaceLockedError.

        Re-entrant within a thread: a command holds it around everything it writes, and the
        stage it runs takes it again. The folder is created here (the lock file lives in it)."""
        if self.root.exists() and not self.root.is_dir():
            raise StageError(f"{self.root}: not a workspace folder (a file is in its place)")
        held = (str(self.root.resolve()), threading.get_ident())
        if _HELD.get(held):
            _HELD[held] += 1
            try:
                yield
            finally:
                _HELD[held] -= 1
            return
        with self._flock():
            _HELD[held] = 1
            try:
                yield
            finally:
                del _HELD[held]

    @contextlib.contextmanager
    def _flock(self) -> Iterator[None]:
        self.root.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.lock_path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = os.pread(fd, 64, 0).decode(errors="replace").strip() or "?"
                raise WorkspaceLockedError(
                    f"{self.root}: workspace is locked by another running process (pid {holder})"
                ) from None
            os.ftruncate(fd, 0)
            os.pwrite(fd, str(os.getpid()).encode(), 0)
            yield
        finally:
            os.close(fd)

    def is_locked(self) -> bool:
        if not self.lock_path.exists():
            return False
        fd = os.open(self.lock_path, os.O_RDONLY)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            return False
        except BlockingIOError:
            return True
        finally:
            os.close(fd)

    # -- stage execution ---------------------------------------------------------------------
    def stage_key(self, stage: str, config: Any, inputs: Mapping[str, str | None]) -> str:
        """Hash of the stage's resolved config, its inputs' hashes and its code version (the
        sources it runs: :func:`pipeline.code_version.code_version`)."""
        return sha256_json(
            {"stage": stage, "config": config, "inputs": inputs, "code": code_version(stage)}
        )

    def run_stage(
        self,
        stage: str,
        config: Any,
        inputs: Mapping[str, str | None],
        body: Callable[[Path, str], dict | None],
        force: bool = False,
        log: Callable[[str], None] = print,
    ) -> StageOutcome:
        """Run ``body(tmp_dir, key)`` atomically unless a done record with the same key exists.

        ``body`` writes the stage's outputs into ``tmp_dir`` and may return extra plain data to
        record in the manifest (``result``). This takes the workspace lock (re-entrant).
        """
        with self.lock():
            key = self.stage_key(stage, config, inputs)
            old = self.record(stage)
            final = self.stage_dir(stage)
            if not force and _is_current(old, key, final):
                log(f"{stage}: up to date (key {key[:12]}), skipped")
                return StageOutcome(stage, True, key, final, old)
            return self._execute(stage, key, inputs, body, old, final)

    def _execute(self, stage, key, inputs, body, old, final) -> StageOutcome:
        for stale in self.root.glob(f".tmp-{stage}-*"):
            shutil.rmtree(stale, ignore_errors=True)
        tmp = self._tmp_dir(stage)
        tmp.mkdir(parents=True)
        rec = {"status": "running", "key": key, "inputs": inputs, "code": code_version(stage),
               "pid": os.getpid(), "started": _now()}
        self._update_record(stage, rec)
        t0, c0 = time.perf_counter(), _cpu_seconds()
        try:
            result = body(tmp, key) or {}
            outputs = hash_tree(tmp)
            replace_dir(tmp, final)
        except BaseException as e:
            shutil.rmtree(tmp, ignore_errors=True)
            rec.update(status="failed", error=f"{type(e).__name__}: {e}", ended=_now())
            rec.update(wall_s=round(time.perf_counter() - t0, 3))
            self._update_record(stage, rec)
            raise
        rec.update(status="done", ended=_now(), outputs=outputs, result=result,
                   wall_s=round(time.perf_counter() - t0, 3),
                   cpu_s=round(_cpu_seconds() - c0, 3), peak_rss_mb=_peak_rss_mb())
        rec.pop("pid", None)
        self._update_record(stage, rec)
        if old is None or old.get("outputs") != outputs:
            self._mark_downstream_stale(stage)
        return StageOutcome(stage, False, key, final, rec)

    def _mark_downstream_stale(self, stage: str) -> None:
        data = self.read_manifest()
        changed = False
        for later in STAGES[STAGES.index(stage) + 1:]:
            rec = data["stages"].get(later)
            if rec and rec.get("status") == "done":
                rec["status"] = "stale"
                changed = True
        if changed:
            self.write_manifest(data)

    def status_rows(self) -> list[dict]:
        """One row per known stage, for ``spslam-pipeline status``."""
        data = self.read_manifest()
        locked = self.is_locked()
        rows = []
        for stage in STAGES:
            rec = data["stages"].get(stage)
            status = "-" if rec is None else rec["status"]
            if status == "running" and not locked:
                status = "interrupted"
            rows.append({
                "stage": stage,
                "status": status,
                "key": (rec or {}).get("key", "")[:12],
                "wall_s": (rec or {}).get("wall_s"),
                "ended": (rec or {}).get("ended", ""),
                "error": (rec or {}).get("error", ""),
            })
        return rows


STATUSES = ("running", "done", "failed", "stale")
_RECORD_TYPES: dict[str, tuple[type | tuple[type, ...], str]] = {
    "key": (str, "string"), "error": (str, "string"), "ended": (str, "string"),
    "outputs": (dict, "object"), "inputs": (dict, "object"), "wall_s": ((int, float), "number")}


def manifest_problem(data: Any) -> str | None:
    """What is wrong with the structure of manifest ``data``, or None: a JSON object whose
    ``stages`` maps known stage names to records, each with a ``status`` of :data:`STATUSES` and,
    where present, fields of the types in ``_RECORD_TYPES`` (``outputs``: file names to hashes)."""
    if not isinstance(data, dict):
        return f"expected a JSON object, got a {type(data).__name__}"
    stages = data.get("stages")
    if not isinstance(stages, dict):
        return f"'stages' must be an object, got a {type(stages).__name__}"
    for stage, rec in stages.items():
        if stage not in STAGES:
            return f"unknown stage '{stage}'"
        if not isinstance(rec, dict):
            return f"stage '{stage}': record must be an object"
        if rec.get("status") not in STATUSES:
            return f"stage '{stage}': status must be one of {', '.join(STATUSES)}"
        for name, (tp, label) in _RECORD_TYPES.items():
            if name in rec and not isinstance(rec[name], tp):
                return f"stage '{stage}': '{name}' must be a {label}"
        if not all(isinstance(k, str) and isinstance(v, str)
                   for k, v in rec.get("outputs", {}).items()):
            return f"stage '{stage}': 'outputs' must map file names to hashes"
    return None


def _check_stage(stage: str) -> None:
    if stage not in STAGES:
        raise ValueError(f"unknown stage {stage!r}")


def _is_current(rec: dict | None, key: str, final: Path) -> TypeGuard[dict]:
    if not rec or rec.get("status") != "done" or rec.get("key") != key:
        return False
    return all((final / rel).is_file() for rel in rec.get("outputs", {}))


def replace_dir(tmp: Path, final: Path) -> None:
    """Move ``tmp`` to ``final``, replacing an older ``final`` as atomically as a folder allows."""
    if final.exists():
        old = final.with_name(f".old-{final.name}-{os.getpid()}")
        os.replace(final, old)
        os.replace(tmp, final)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, final)


def _now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S%z")


def _cpu_seconds() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _peak_rss_mb() -> float:
    """Peak resident memory of this process so far, in MiB (Linux reports KiB)."""
    return round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
