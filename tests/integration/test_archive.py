"""``spslam-pipeline archive`` / ``verify``: a self-checking archive, a damaged member named, and a
rerun that reproduces the trajectory bitwise on the CPU."""

import hashlib
import io
import json
import tarfile

import pytest

from tests.archive_helpers import build_tar, flip_member_byte, raw_tar, write_zst
from tests.helpers import assert_one_line_error, run_cli, tiny_scene
from tests.integration.test_run_chain import FAST


@pytest.fixture(scope="module")
def archived(tmp_path_factory):
    """A tiny scan run through the chain (to eval), and its archive."""
    tmp = tmp_path_factory.mktemp("archive")
    scene = tiny_scene(tmp, frames=4)
    ws = tmp / "ws"
    capsys = _NoCapture()
    code, out, err = run_cli(capsys, "run", scene, ws, "--recipe", "synthetic",
                             *[a for s in FAST for a in ("--set", s)])
    assert code == 0, err
    archive = tmp / "scan.tar.zst"
    code, out, err = run_cli(capsys, "archive", ws, archive)
    assert code == 0, err
    return ws, archive


class _NoCapture:
    """run_cli wants a capsys; module fixtures have none, so output goes to the terminal."""

    @staticmethod
    def readouterr():
        class _Out:
            out = err = ""
        return _Out()


def _names(archive):
    with tarfile.open(fileobj=io.BytesIO(raw_tar(archive))) as tar:
        return tar.getnames()


def test_archive_holds_the_scan_and_verifies(archived, capsys):
    ws, archive = archived
    names = _names(archive)
    for want in ("manifest.json", "config.yaml", "versions.json", "SHA256SUMS",
                 "ingest/scan.mcap", "slam/trajectory.txt", "slam/model.pt", "mesh/mesh.ply",
                 "refine/trajectory.txt", "texture/mesh_textured.glb", "eval/metrics.json",
                 "eval/report.md"):
        assert want in names, want
    assert names[-1] == "SHA256SUMS"
    assert not any(n.startswith(".") or "/." in n for n in names)
    code, out, err = run_cli(capsys, "verify", archive)
    assert code == 0, err
    assert f"{len(names)} members" in out and "ingest, slam, refine, mesh, texture, eval" in out


@pytest.mark.parametrize("member", ["ingest/scan.mcap", "slam/trajectory.txt", "mesh/mesh.ply",
                                    "eval/metrics.json", "manifest.json", "config.yaml",
                                    "versions.json"])
def test_a_flipped_byte_names_the_member(archived, tmp_path, capsys, member):
    bad = flip_member_byte(archived[1], member, tmp_path / "bad.tar.zst")
    code, out, err = run_cli(capsys, "verify", bad)
    assert_one_line_error(code, err, str(bad), f"member {member}:", "SHA256SUMS")


def test_a_flipped_byte_in_the_sums_fails(archived, tmp_path, capsys):
    bad = flip_member_byte(archived[1], "SHA256SUMS", tmp_path / "bad.tar.zst")
    code, out, err = run_cli(capsys, "verify", bad)
    assert_one_line_error(code, err, str(bad), "SHA256SUMS")


def test_rehashed_sums_do_not_hide_a_change_from_the_manifest(archived, tmp_path, capsys):
    """Alter the trajectory and rewrite SHA256SUMS to match: the manifest still disagrees."""
    with tarfile.open(fileobj=io.BytesIO(raw_tar(archived[1]))) as tar:
        files = {m.name: tar.extractfile(m).read() for m in tar if m.isreg()}
    files["slam/trajectory.txt"] += b"# appended\n"
    files["SHA256SUMS"] = "".join(f"{hashlib.sha256(d).hexdigest()}  {n}\n"
                                  for n, d in files.items() if n != "SHA256SUMS").encode()
    bad = write_zst(tmp_path / "bad.tar.zst", build_tar(list(files.items())))
    code, out, err = run_cli(capsys, "verify", bad)
    assert_one_line_error(code, err, "member slam/trajectory.txt:", "manifest")


def test_verify_rerun_reproduces_the_trajectory_bitwise(archived, tmp_path, capsys):
    ws, archive = archived
    rerun = tmp_path / "rerun"
    code, out, err = run_cli(capsys, "verify", archive, "--rerun", rerun)
    assert code == 0, err
    assert "trajectory" in out and "bitwise equal" in out and "ate.rmse" in out
    assert "MISMATCH" not in out
    assert (rerun / "slam" / "trajectory.txt").read_bytes() == \
        (ws / "slam" / "trajectory.txt").read_bytes()
    new = json.loads((rerun / "manifest.json").read_text())["stages"]
    old = json.loads((ws / "manifest.json").read_text())["stages"]
    assert new["ingest"]["outputs"] == old["ingest"]["outputs"]
    assert new["slam"]["key"] == old["slam"]["key"]  # same input, config and code
    code, out, err = run_cli(capsys, "verify", archive, "--rerun", rerun)
    assert_one_line_error(code, err, "new or empty")


def test_archive_refuses_a_workspace_that_disagrees_with_its_manifest(archived, tmp_path, capsys):
    import shutil

    ws = tmp_path / "ws"
    shutil.copytree(archived[0], ws)
    with open(ws / "mesh" / "mesh.ply", "ab") as f:
        f.write(b"\0")
    code, out, err = run_cli(capsys, "archive", ws, tmp_path / "a.tar.zst")
    assert_one_line_error(code, err, str(ws / "mesh" / "mesh.ply"), "changed")
    assert not (tmp_path / "a.tar.zst").exists()
    code, out, err = run_cli(capsys, "archive", tmp_path / "empty-ws-dir", tmp_path / "b.tar.zst")
    assert code == 2
