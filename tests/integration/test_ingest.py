"""ingest end to end: round trip, bad input through the CLI, kill-and-rerun, status."""

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline.io.mcap_io import ScanReader
from pipeline.workspace import Workspace
from tests.helpers import assert_one_line_error, kill_cli_after, run_cli, tiny_scene


def _manifest_status(ws: Path, stage="ingest"):
    m = ws / "manifest.json"
    if not m.exists():
        return None
    return json.loads(m.read_text())["stages"].get(stage, {}).get("status")


def _tum_list(scene: Path, name: str) -> list[tuple[str, str]]:
    rows = []
    for line in (scene / name).read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            t, p = line.split()[:2]
            rows.append((t, p))
    return rows


def test_ingest_round_trip_and_skip(tmp_path, capsys):
    scene = tiny_scene(tmp_path)
    ws = tmp_path / "ws"
    code, out, err = run_cli(capsys, "ingest", scene, ws)
    assert code == 0, err
    assert _manifest_status(ws) == "done"
    reader = ScanReader(ws / "ingest" / "scan.mcap")
    frames = list(reader)
    assert len(frames) == len(reader) == 4
    rgb_rows, depth_rows = _tum_list(scene, "rgb.txt"), _tum_list(scene, "depth.txt")
    for f, (_, rp), (_, dp) in zip(frames, rgb_rows, depth_rows, strict=True):
        np.testing.assert_array_equal(f.depth_raw,
                                      cv2.imread(str(scene / dp), cv2.IMREAD_UNCHANGED))
        np.testing.assert_array_equal(f.rgb, cv2.imread(str(scene / rp))[..., ::-1])
        assert f.pose_gt is not None
    meta = reader.info.raw
    assert meta["format"] == "tum" and meta["depth_scale"] == 5000
    assert len(meta["source_files"]) >= 8
    assert meta["gt_mesh"] == str((scene / "mesh.ply").resolve())  # synth's ground-truth mesh
    assert (ws / "ingest" / "provenance.json").exists() and (ws / "config.yaml").exists()
    code, out, _ = run_cli(capsys, "ingest", scene, ws)
    assert code == 0 and "up to date" in out
    code, out, _ = run_cli(capsys, "status", ws)
    assert code == 0 and "ingest" in out and "done" in out


def test_stride_start_end(tmp_path, capsys):
    scene = tiny_scene(tmp_path)
    ws = tmp_path / "ws"
    code, _, err = run_cli(capsys, "ingest", scene, ws, "--start", 1, "--stride", 2)
    assert code == 0, err
    frames = list(ScanReader(ws / "ingest" / "scan.mcap"))
    assert len(frames) == 2
    dp = _tum_list(scene, "depth.txt")[3][1]
    np.testing.assert_array_equal(frames[1].depth_raw,
                                  cv2.imread(str(scene / dp), cv2.IMREAD_UNCHANGED))
    # a changed selection reruns the stage
    code, out, _ = run_cli(capsys, "ingest", scene, ws, "--start", 0, "--stride", 1, "--end", 1)
    assert code == 0 and "up to date" not in out
    assert len(ScanReader(ws / "ingest" / "scan.mcap")) == 1


def _break_missing_folder(scene):
    return scene / "nowhere"


def _break_missing_file(scene):
    (scene / "depth.txt").unlink()
    return scene


def _break_missing_image(scene):
    (scene / _tum_list(scene, "depth.txt")[2][1]).unlink()
    return scene


def _break_truncated_image(scene):
    p = scene / _tum_list(scene, "rgb.txt")[2][1]
    p.write_bytes(p.read_bytes()[:100])
    return scene


def _break_depth_dtype(scene):
    p = scene / _tum_list(scene, "depth.txt")[1][1]
    cv2.imwrite(str(p), np.zeros((48, 64), np.uint8))
    return scene


def _break_depth_size(scene):
    p = scene / _tum_list(scene, "depth.txt")[1][1]
    cv2.imwrite(str(p), np.zeros((24, 32), np.uint16))
    return scene


def _break_color_size(scene):
    p = scene / _tum_list(scene, "rgb.txt")[1][1]
    cv2.imwrite(str(p), np.zeros((24, 32, 3), np.uint8))
    return scene


def _break_intrinsics(scene):
    (scene / "intrinsics.json").write_text("{not json")
    return scene


def _break_pose_line(scene):
    lines = (scene / "groundtruth.txt").read_text().splitlines()
    idx = next(i for i, ln in enumerate(lines) if ln and not ln.startswith("#"))
    lines[idx] = lines[idx].split()[0] + " 1.0 zero 3"
    (scene / "groundtruth.txt").write_text("\n".join(lines) + "\n")
    return scene


def _break_timestamps(scene):
    rows = _tum_list(scene, "depth.txt")
    text = "".join(f"{float(t) + 500:.6f} {p}\n" for t, p in rows)
    (scene / "depth.txt").write_text(text)
    return scene


def _break_empty(scene):
    (scene / "rgb.txt").write_text("# timestamp filename\n")
    (scene / "depth.txt").write_text("# timestamp filename\n")
    return scene


BAD_INPUTS = {
    "missing folder": (_break_missing_folder, "nowhere"),
    "missing file": (_break_missing_file, "depth.txt"),
    "missing image": (_break_missing_image, ".png"),
    "truncated image": (_break_truncated_image, ".png"),
    "depth dtype": (_break_depth_dtype, ".png"),
    "depth size": (_break_depth_size, ".png"),
    "colour/depth size": (_break_color_size, ".png"),
    "malformed intrinsics": (_break_intrinsics, "intrinsics.json"),
    "unparsable pose": (_break_pose_line, "groundtruth.txt"),
    "unassociable timestamps": (_break_timestamps, "scene"),
    "empty sequence": (_break_empty, "scene"),
}


@pytest.mark.parametrize("case", sorted(BAD_INPUTS))
def test_bad_input_is_one_line_exit_2_and_nothing_done(tmp_path, capsys, case):
    breaker, needle = BAD_INPUTS[case]
    src = breaker(tiny_scene(tmp_path))
    ws = tmp_path / "ws"
    code, _, err = run_cli(capsys, "ingest", src, ws, "--format", "tum")
    assert_one_line_error(code, err, needle)
    assert _manifest_status(ws) != "done"
    assert not (ws / "ingest").exists()
    assert not list(ws.glob(".tmp-*")) if ws.exists() else True


def test_unknown_layout_is_one_line(tmp_path, capsys):
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "x.txt").write_text("hello")
    code, _, err = run_cli(capsys, "ingest", tmp_path / "junk", tmp_path / "ws")
    assert_one_line_error(code, err, "junk", "no known dataset layout")


def test_locked_workspace_is_refused(tmp_path, capsys):
    scene = tiny_scene(tmp_path)
    ws = tmp_path / "ws"
    ws.mkdir()
    holder = subprocess.Popen(
        [sys.executable, "-c",
         "import sys,time; from pipeline.workspace import Workspace\n"
         "with Workspace(sys.argv[1]).lock():\n print('locked', flush=True); time.sleep(30)",
         str(ws)],
        stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        code, _, err = run_cli(capsys, "ingest", scene, ws)
        assert_one_line_error(code, err, "locked", str(ws))
        assert _manifest_status(ws) is None
    finally:
        holder.kill()
        holder.wait()


def _long_scene(tmp_path: Path, n: int) -> Path:
    """A TUM scene of n frames that reuses the same image files (cheap to build)."""
    scene = tiny_scene(tmp_path, frames=2, width=320, height=240)
    for name in ("rgb.txt", "depth.txt"):
        rows = _tum_list(scene, name)
        text = "".join(f"{1000 + i / 30:.6f} {rows[i % 2][1]}\n" for i in range(n))
        (scene / name).write_text("# list\n" + text)
    (scene / "groundtruth.txt").unlink()
    return scene


def test_killed_ingest_reruns_to_a_complete_mcap(tmp_path, capsys):
    scene = _long_scene(tmp_path, 40)
    ws = tmp_path / "ws"
    # killed after 20 of the 40 frames are written to the temp MCAP
    kill_cli_after(["ingest", scene, ws, "--set", "ingest.compression=none"],
                   "pipeline.io.mcap_io:ScanWriter.write_frame", calls=20)
    assert list(ws.glob(".tmp-ingest-*/scan.mcap"))
    assert _manifest_status(ws) == "running"
    assert not (ws / "ingest" / "scan.mcap").exists()
    rows = {r["stage"]: r["status"] for r in Workspace(ws).status_rows()}
    assert rows["ingest"] == "interrupted"
    code, _, err = run_cli(capsys, "ingest", scene, ws, "--set", "ingest.compression=none")
    assert code == 0, err
    assert _manifest_status(ws) == "done"
    assert not list(ws.glob(".tmp-*"))
    assert sum(1 for _ in ScanReader(ws / "ingest" / "scan.mcap")) == 40
