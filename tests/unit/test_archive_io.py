"""Unsafe archives are refused before anything is written; the rerun's comparisons can fail."""

import tarfile

import pytest

from pipeline.archive.archive_io import extract, read_archive
from pipeline.archive.reproduce import compare_metrics, compare_trajectories
from pipeline.errors import ArchiveError
from tests.archive_helpers import build_tar, write_zst
from tests.helpers import assert_one_line_error, run_cli


def _link(name, target, kind=tarfile.SYMTYPE):
    info = tarfile.TarInfo(name)
    info.type, info.linkname = kind, target
    return info


def _device(name):
    info = tarfile.TarInfo(name)
    info.type, info.devmajor, info.devminor = tarfile.CHRTYPE, 1, 3
    return info


MALICIOUS = {
    "traversal": ([("ok.txt", b"x"), ("../evil.txt", b"pwned")], "../evil.txt", "'..'"),
    "nested-traversal": ([("a/../../evil.txt", b"pwned")], "a/../../evil.txt", "'..'"),
    "absolute": ([("/tmp/spslam-evil.txt", b"pwned")], "/tmp/spslam-evil.txt", "absolute"),
    "symlink-escape": ([_link("escape", "../../etc"), ("escape/passwd", b"pwned")], "escape",
                       "link"),
    "hardlink": ([("ok.txt", b"x"), _link("hard", "/etc/passwd", tarfile.LNKTYPE)], "hard",
                 "link"),
    "device": ([_device("dev/null")], "dev/null", "device"),
    "duplicate": ([("a.txt", b"1"), ("a.txt", b"2")], "a.txt", "twice"),
}


@pytest.mark.parametrize("case", sorted(MALICIOUS))
def test_unsafe_members_are_refused(tmp_path, capsys, case):
    members, bad, needle = MALICIOUS[case]
    archive = write_zst(tmp_path / f"{case}.tar.zst", build_tar(members))
    dest = tmp_path / "sub" / "dest"
    with pytest.raises(ArchiveError) as e:
        extract(archive, dest)
    assert f"{archive}: member {bad}: " in str(e.value) and needle in str(e.value)
    assert not (tmp_path / "sub" / "evil.txt").exists() and not (tmp_path / "evil.txt").exists()
    assert not (dest / "escape").exists()
    code, out, err = run_cli(capsys, "verify", archive)
    assert_one_line_error(code, err, str(archive), f"member {bad}:", needle)


def test_oversized_member_is_refused(tmp_path, capsys):
    archive = write_zst(tmp_path / "big.tar.zst", build_tar([("big.bin", b"\0" * 4096)]))
    assert read_archive(archive, max_bytes=4096)[0]  # at the limit it is read
    with pytest.raises(ArchiveError, match="big.bin: 4096 bytes, over the limit of 4095"):
        read_archive(archive, max_bytes=4095)
    code, out, err = run_cli(capsys, "verify", archive, "--max-member-bytes", "100")
    assert_one_line_error(code, err, str(archive), "member big.bin:", "over the limit")


def test_extract_writes_safe_members_below_dest(tmp_path):
    archive = write_zst(tmp_path / "ok.tar.zst", build_tar([("a/b.txt", b"hi"), ("c", b"!")]))
    out = extract(archive, tmp_path / "d", {"a/b.txt"})
    assert list(out) == ["a/b.txt"] and out["a/b.txt"].read_bytes() == b"hi"
    assert not (tmp_path / "d" / "c").exists()


def test_not_an_archive(tmp_path, capsys):
    junk = tmp_path / "junk.tar.zst"
    junk.write_bytes(b"definitely not zstd")
    code, out, err = run_cli(capsys, "verify", junk)
    assert_one_line_error(code, err, str(junk), "not a readable")
    code, out, err = run_cli(capsys, "verify", tmp_path / "missing.tar.zst")
    assert_one_line_error(code, err, "no such archive")


def _traj(path, dx=0.0):
    path.write_text(f"0.000000 {dx:.9f} 0 0 0 0 0 1\n1.000000 0.1 0 0 0 0 0 1\n")
    return path


def test_trajectory_comparison(tmp_path):
    a, b = _traj(tmp_path / "a.txt"), _traj(tmp_path / "b.txt")
    assert compare_trajectories(a, b, bitwise=True).ok
    near = _traj(tmp_path / "near.txt", 1e-6)
    assert not compare_trajectories(a, near, bitwise=True).ok
    assert compare_trajectories(a, near, bitwise=False).ok
    assert not compare_trajectories(a, _traj(tmp_path / "far.txt", 0.01), bitwise=False).ok


def test_metric_comparison():
    a = {"ate": {"rmse": 0.010}, "reconstruction": None}
    assert [c.ok for c in compare_metrics(a, {"ate": {"rmse": 0.010}}, exact=True)] == [True]
    assert [c.ok for c in compare_metrics(a, {"ate": {"rmse": 0.0101}}, exact=True)] == [False]
    assert [c.ok for c in compare_metrics(a, {"ate": {"rmse": 0.0101}}, exact=False)] == [True]
    assert [c.ok for c in compare_metrics(a, {"ate": {"rmse": 0.02}}, exact=False)] == [False]
    assert [c.ok for c in compare_metrics(a, {"ate": None}, exact=False)] == [False]
