"""``spslam-pipeline archive`` and ``verify``: one self-checking file per scan.

An archive is a zstd-compressed tar with, at its top level::

    manifest.json     the workspace's manifest (the truth about every stage)
    config.yaml       the resolved config
    versions.json     project version, code version, Python, platform and package versions
    <stage>/<file>    every output the manifest records for each stage that is done, in chain
                      order: the input MCAP (ingest/scan.mcap), the trajectory, model, mesh(es),
                      texture and report, whatever stages exist and are done
    SHA256SUMS        the sha256 of every other member (``sha256sum -c`` reads it)

:func:`verify_archive` checks every hash, then the manifest against the members: each output hash
it records for a done stage must match the archived file, and no stage file may be unrecorded.
"""

from __future__ import annotations

import hashlib
import json
import platform
import sys
from dataclasses import dataclass
from pathlib import Path

from pipeline.archive.archive_io import (
    MAX_MEMBER_BYTES,
    name_problem,
    read_archive,
    write_archive_file,
)
from pipeline.code_version import code_version
from pipeline.errors import ArchiveError, StageError
from pipeline.provenance import package_versions
from pipeline.workspace import STAGES, Workspace, manifest_problem
from spslam.hashing import sha256_file

SUMS = "SHA256SUMS"
MANIFEST = "manifest.json"
CONFIG = "config.yaml"
VERSIONS = "versions.json"
EXTRA_PACKAGES = ("dask", "distributed", "dask-jobqueue", "zstandard")


@dataclass(frozen=True)
class ArchiveInfo:
    """What an archive holds (returned by :func:`write_archive` and :func:`verify_archive`)."""

    path: Path
    members: int
    stages: tuple[str, ...]
    versions: dict


def done_stages(manifest: dict) -> list[str]:
    """Stages recorded done, in chain order."""
    return [s for s in STAGES if (manifest["stages"].get(s) or {}).get("status") == "done"]


def versions() -> dict:
    """Project and package versions of this installation."""
    import importlib.metadata

    from pipeline import __version__

    pkgs = package_versions()
    for name in EXTRA_PACKAGES:
        try:
            pkgs[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            continue
    return {"project": __version__, "code_version": code_version(),
            "python": sys.version.split()[0], "platform": platform.platform(), "packages": pkgs}


def _stage_members(ws: Workspace, manifest: dict) -> list[tuple[str, Path, str]]:
    """(member name, file, sha256) of every recorded output of the done stages, checked."""
    members = []
    for stage in done_stages(manifest):
        for rel, digest in sorted(manifest["stages"][stage].get("outputs", {}).items()):
            path = _inside(ws, stage, rel)
            if not path.is_file() or sha256_file(path) != digest:
                raise StageError(f"{path}: missing or changed since the manifest recorded it; "
                                 f"rerun `spslam-pipeline {stage}`")
            members.append((f"{stage}/{rel}", path, digest))
    return members


def _inside(ws: Workspace, stage: str, rel: str) -> Path:
    """The file of output ``rel`` of ``stage``, refused (ArchiveError) unless its member name is
    a clean relative path and the file, links resolved, lies inside the workspace."""
    path = ws.stage_dir(stage) / rel
    problem = name_problem(rel)
    if problem is None and not path.resolve().is_relative_to(ws.root.resolve()):
        problem = "resolves outside it"
    if problem:
        raise ArchiveError(f"{ws.manifest_path}: output {rel!r} of stage '{stage}' is not a file "
                           f"inside the workspace ({problem}); refused")
    return path


def write_archive(ws: Workspace, out: Path) -> ArchiveInfo:
    """Archive workspace ``ws`` into ``out`` (atomically), holding the workspace lock."""
    ws.require_existing()
    with ws.lock():
        manifest = ws.read_manifest()
        stages = done_stages(manifest)
        if "ingest" not in stages:
            raise StageError(f"{ws.root}: nothing to archive: stage 'ingest' is not done")
        if not ws.config_path.is_file():
            raise StageError(f"{ws.config_path}: missing resolved config")
        vers = json.dumps(versions(), indent=2, sort_keys=True).encode()
        small = [(MANIFEST, ws.manifest_path.read_bytes()), (CONFIG, ws.config_path.read_bytes()),
                 (VERSIONS, vers)]
        members: list[tuple[str, bytes | Path, str]] = [
            (n, c, hashlib.sha256(c).hexdigest()) for n, c in small]
        members += _stage_members(ws, manifest)
        sums = "".join(f"{digest}  {name}\n" for name, _, digest in members)
        write_archive_file(out, [(n, c) for n, c, _ in members] + [(SUMS, sums.encode())])
    return ArchiveInfo(Path(out), len(members) + 1, tuple(stages), json.loads(vers))


def parse_sums(archive: Path, text: bytes) -> dict[str, str]:
    out = {}
    for i, line in enumerate(text.decode(errors="replace").splitlines(), 1):
        digest, sep, name = line.partition("  ")
        if not sep or len(digest) != 64 or not name:
            raise ArchiveError(f"{archive}: member {SUMS}: line {i} is malformed")
        out[name] = digest
    return out


def _check_sums(archive: Path, hashes: dict[str, str], sums: dict[str, str]) -> None:
    for name, digest in hashes.items():
        if name == SUMS:
            continue
        if name not in sums:
            raise ArchiveError(f"{archive}: member {name}: not listed in {SUMS}")
        if sums[name] != digest:
            raise ArchiveError(f"{archive}: member {name}: sha256 does not match {SUMS} "
                               "(damaged or altered)")
    for name in sorted(sums.keys() - hashes.keys()):
        raise ArchiveError(f"{archive}: member {name}: listed in {SUMS} but missing")


def _check_manifest(archive: Path, hashes: dict[str, str], manifest: dict) -> list[str]:
    stages = done_stages(manifest)
    recorded = set()
    for stage in stages:
        for rel, digest in manifest["stages"][stage].get("outputs", {}).items():
            name = f"{stage}/{rel}"
            recorded.add(name)
            if name not in hashes:
                raise ArchiveError(f"{archive}: member {name}: recorded in the manifest but "
                                   "missing")
            if hashes[name] != digest:
                raise ArchiveError(f"{archive}: member {name}: sha256 does not match the "
                                   f"manifest's record of stage '{stage}'")
    for name in sorted(hashes.keys() - recorded - {SUMS, MANIFEST, CONFIG, VERSIONS}):
        raise ArchiveError(f"{archive}: member {name}: not recorded in the manifest")
    if "ingest" not in stages:
        raise ArchiveError(f"{archive}: member {MANIFEST}: stage 'ingest' is not done")
    return stages


def _json_member(archive: Path, name: str, kept: dict[str, bytes]) -> dict:
    try:
        data = json.loads(kept[name])
    except KeyError:
        raise ArchiveError(f"{archive}: member {name}: missing") from None
    except ValueError as e:
        raise ArchiveError(f"{archive}: member {name}: unreadable JSON ({e})") from None
    if not isinstance(data, dict):
        raise ArchiveError(f"{archive}: member {name}: not a JSON object")
    return data


def verify_archive(archive: Path, max_bytes: int = MAX_MEMBER_BYTES) -> ArchiveInfo:
    """Check every member's hash and the manifest's consistency; ArchiveError on any problem."""
    archive = Path(archive)
    hashes, kept = read_archive(archive, {SUMS, MANIFEST, VERSIONS}, max_bytes)
    if SUMS not in kept:
        raise ArchiveError(f"{archive}: member {SUMS}: missing")
    _check_sums(archive, hashes, parse_sums(archive, kept[SUMS]))
    if CONFIG not in hashes:
        raise ArchiveError(f"{archive}: member {CONFIG}: missing")
    manifest = _json_member(archive, MANIFEST, kept)
    problem = manifest_problem(manifest) if "stages" in manifest else "no stage records"
    if problem:
        raise ArchiveError(f"{archive}: member {MANIFEST}: {problem}")
    stages = _check_manifest(archive, hashes, manifest)
    return ArchiveInfo(archive, len(hashes), tuple(stages), _json_member(archive, VERSIONS, kept))
