"""The input boundary: every bad input to every command is one line on stderr and exit code 2.

Each corpus case builds its bad input in a fresh box folder (a copy of a shared ingested
workspace, a damaged file, ...), runs the CLI in-process and checks: exit code 2, exactly one
stderr line naming the file or config key and the problem, no traceback, the manifest unchanged
(or the stage recorded failed) and nothing written in the box outside the workspace.
"""

from __future__ import annotations

import csv
import io
import json
import os
import shutil
import subprocess
import sys
import tarfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import pytest
import zstandard

from pipeline.io.mcap_io import METADATA_NAME, ScanReader, ScanWriter
from tests.helpers import assert_one_line_error, run_cli

FAST = ["mapping.iters_first=10", "mapping.iters=2", "tracking.iters=2", "tracking.pixels=64",
        "mapping.pixels=128", "pixeldb.per_frame=200", "slam.checkpoint.every=100",
        "refine.iters=2", "refine.pixels=128", "refine.eval_pixels=32"]
FAST_SETS = [a for s in FAST for a in ("--set", s)]


@pytest.fixture(scope="module")
def shared(tmp_path_factory):
    """A 3-frame 32x24 generated scene, its ingested workspace and an archive of it (built once)."""
    from pipeline.cli import main
    from pipeline.synth.synth import SynthOptions, generate

    root = tmp_path_factory.mktemp("bad-inputs")
    scene = root / "scene"
    generate(scene, SynthOptions(frames=3, width=32, height=24))
    for args in (["ingest", scene, root / "ws"], ["archive", root / "ws", root / "ws.tar.zst"]):
        try:
            main([str(a) for a in args])
        except SystemExit as e:
            assert not e.code, args
    return {"scene": scene, "ws": root / "ws", "archive": root / "ws.tar.zst"}


@dataclass
class Box:
    """A case's folder: ``ws`` a private copy of the ingested workspace, ``scene`` of the scene
    on demand; every file in ``root`` outside ``ws`` must be unchanged by the command."""

    root: Path
    shared: dict
    ws: Path = field(init=False)

    def __post_init__(self):
        self.ws = self.root / "ws"
        shutil.copytree(self.shared["ws"], self.ws)

    def scene(self) -> Path:
        dst = self.root / "scene"
        if not dst.exists():
            shutil.copytree(self.shared["scene"], dst)
        return dst

    def file(self, name: str, data: bytes | str) -> Path:
        p = self.root / name
        p.write_bytes(data.encode() if isinstance(data, str) else data)
        return p

    def manifest(self) -> dict:
        return json.loads((self.ws / "manifest.json").read_text())

    def set_manifest(self, data) -> None:
        (self.ws / "manifest.json").write_text(json.dumps(data))


BINARY = bytes(range(256)) * 4


# --------------------------------------------------------------------------- damaged inputs
def _scan_meta(box: Box) -> dict:
    return dict(ScanReader(box.ws / "ingest" / "scan.mcap").info.raw)


def _write_scan(box: Box, meta: dict | None = None, raw_meta: dict | None = None,
                depth_encoding: str = "16UC1") -> None:
    """Replace WS's scan with a 2-frame one: its metadata ``meta`` (JSON-encoded) or
    ``raw_meta`` (stored as given), its depth images in ``depth_encoding``."""
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage

    meta = meta if meta is not None else _scan_meta(box)
    path = box.ws / "ingest" / "scan.mcap"
    with ScanWriter(path, compression="none") as w:
        for i in range(2):
            w.write_frame(i, 0.1 * i, np.zeros((24, 32, 3), np.uint8),
                          np.full((24, 32), 1000, np.uint16), np.eye(3), None)
        if depth_encoding != "16UC1":
            msg = RawImage(frame_id="camera", width=32, height=24, encoding=depth_encoding,
                           step=32 * 4, data=bytes(32 * 24 * 4))
            w._put("/camera/depth", msg, 10**9, 2)
            w._put("/camera/color", RawImage(frame_id="camera", width=32, height=24,
                                             encoding="rgb8", step=96,
                                             data=bytes(32 * 24 * 3)), 10**9, 2)
            meta = {**meta, "num_frames": 3}
        if raw_meta is not None:
            w._writer.add_metadata(METADATA_NAME, raw_meta)
        else:
            w.add_metadata(meta)


def _json_channel_scan(box: Box) -> None:
    from mcap.writer import Writer

    path = box.ws / "ingest" / "scan.mcap"
    meta = {k: json.dumps(v) for k, v in _scan_meta(box).items()}
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("foxglove.RawImage", "jsonschema", b"{}")
        for topic in ("/camera/color", "/camera/depth"):
            cid = w.register_channel(topic, "json", sid)
            w.add_message(cid, 0, b'{"encoding": "rgb8"}', 0, sequence=0)
        w.add_metadata(METADATA_NAME, meta)
        w.finish()


def _flip_scan(box: Box, how: str) -> None:
    path = box.ws / "ingest" / "scan.mcap"
    data = path.read_bytes()
    if how == "random":
        path.write_bytes(np.random.default_rng(0).bytes(len(data)))
    else:
        path.write_bytes(data[: len(data) // 2])


def _bad_archive(box: Box, how: str) -> Path:
    """A damaged copy of the shared archive, or one holding a member of a bad name."""
    out = box.root / "bad.tar.zst"
    data = bytearray(box.shared["archive"].read_bytes())
    if how == "flip":
        data[len(data) // 2] ^= 0x10
        out.write_bytes(bytes(data))
    elif how == "half":
        out.write_bytes(bytes(data[: len(data) // 2]))
    elif how == "random":
        out.write_bytes(np.random.default_rng(1).bytes(4096))
    else:  # a member name
        _raw_tar(out, how)
    return out


def _raw_tar(out: Path, name: str) -> None:
    """A .tar.zst with one member named ``name`` as given (tarfile keeps a TarInfo's name)."""
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w", format=tarfile.USTAR_FORMAT) as tar:
        info = tarfile.TarInfo(name)
        info.size = 1
        tar.addfile(info, io.BytesIO(b"x"))
    out.write_bytes(zstandard.ZstdCompressor().compress(buf.getvalue()))


def _escape_manifest(box: Box, rel: str) -> None:
    m = box.manifest()
    m["stages"]["ingest"]["outputs"][rel] = "0" * 64
    box.set_manifest(m)


def _broken_rosbag(box: Box) -> Path:
    bag = box.root / "bag"
    bag.mkdir()
    (bag / "metadata.yaml").write_text("rosbag2_bagfile_information:\n  version: [9\n  x: :\n")
    return bag


def _truncate_png(box: Box) -> Path:
    scene = box.scene()
    png = sorted((scene / "rgb").glob("*.png"))[1]
    png.write_bytes(png.read_bytes()[: png.stat().st_size // 2])
    return scene


def _folder(box: Box) -> Path:
    """An empty folder in the box (not a workspace)."""
    (box.root / "folder").mkdir()
    return box.root / "folder"


def _batch_file(box: Box, scans: str) -> Path:
    return box.file("batch.yaml", f"scans:\n{scans}")


def _zero_depth(scene: Path, frames=None) -> Path:
    import cv2

    for i, p in enumerate(sorted((scene / "depth").glob("*.png"))):
        if frames is None or i in frames:
            img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
            assert img is not None, p
            cv2.imwrite(str(p), np.zeros(img.shape, np.uint16))
    return scene


# --------------------------------------------------------------------------- the corpus
@dataclass(frozen=True)
class Case:
    """A bad input: ``args(box)`` builds it and returns the command line; the error line must
    hold every string of ``needles(box)``; ``failed`` names a stage the command may record
    failed (else the manifest must be unchanged)."""

    id: str
    args: Callable[[Box], list]
    needles: Callable[[Box], tuple] = lambda box: ()
    failed: str | None = None


def _set(cmd: str, item: str) -> Case:
    """``CMD [SRC] WS --set ITEM`` with a bad ITEM; the error names its key."""
    def args(b: Box) -> list:
        return [cmd, *([b.scene()] if cmd == "ingest" else []), b.ws, "--set", item]

    return Case(f"{cmd}-{item}", args, lambda b: (item.split("=")[0],))


BAD_SETS = {
    "slam": ["volume.voxel_size=-0.04", "volume.voxel_size=0", "volume.truncation=0",
             "tracking.pixels=0", "tracking.iters=-3", "mapping.every=0", "mapping.pixels=0",
             "pixeldb.per_frame=0", "decoder.point_input=bogus", "device=tpu",
             "render.n_uniform=0", "slam.checkpoint.every=-5", "slam.threads=-2",
             "volume.fusion_mode=blend", "encoder.init=zeros", "mapping.strategy=best",
             "mapping.heldout_every=1", "mapping.covis_threshold=2", "tracking.iters=many",
             "tracking.iterz=3", "slam.min_depth_fraction=1.5", "encoder.pixel_stride=0",
             "volume.max_depth=0", "triplane.cell=-1", "loss.sdf=-1", "decoder.layers=0"],
    "ingest": ["ingest.compression=bogus", "ingest.format=kinect", "ingest.max_time_diff=-1",
               "ingest.end=-7"],
    "refine": ["refine.iters=-1", "refine.pixels=0", "refine.lr_final=-1",
               "refine.checkpoint.every=0"],
    "mesh": ["mesh.step=0", "mesh.block_voxels=0", "mesh.decimate_to=-1", "mesh.cull=nope"],
    "texture": ["texture.size=8", "texture.mode=paint", "texture.min_cos=3", "texture.chunk=0"],
    "eval": ["eval.threshold=-1", "eval.recon_points=0", "eval.render_stride=0",
             "eval.align=bogus", "eval.mesh_align=best", "eval.rpe_unit=hours",
             "eval.heldout_every=0"],
    "run": ["tracking.iters=-3", "mapping.pixels=0"],
}

CASES = [_set(cmd, item) for cmd, items in BAD_SETS.items() for item in items] + [
    # --- overrides and options
    Case("slam-value-then-key", lambda b: ["slam", b.ws, "--set", "tracking=5", "--set",
                                           "tracking.iters=3"], lambda b: ("tracking",)),
    Case("ingest-start-negative", lambda b: ["ingest", b.scene(), b.ws, "--start", "-5"],
         lambda b: ("ingest.start",)),
    Case("ingest-stride-0", lambda b: ["ingest", b.scene(), b.ws, "--stride", "0"],
         lambda b: ("ingest.stride",)),
    Case("ingest-stride-negative", lambda b: ["ingest", b.scene(), b.ws, "--stride", "-3"],
         lambda b: ("ingest.stride",)),
    Case("refine-iters-negative", lambda b: ["refine", b.ws, "--iters", "-1"],
         lambda b: ("refine.iters",)),
    Case("mesh-step-negative", lambda b: ["mesh", b.ws, "--step", "-1"],
         lambda b: ("mesh.step",)),
    Case("texture-size-small", lambda b: ["texture", b.ws, "--size", "4"],
         lambda b: ("texture.size",)),
    Case("slam-device-choice", lambda b: ["slam", b.ws, "--device", "tpu"],
         lambda b: ("device", "cuda:N")),
    Case("pretrain-encoder-unknown-key", lambda b: ["pretrain-encoder", "--out", b.root / "e.pt",
                                            "--set", "nope=1"], lambda b: ("nope",)),
    Case("pretrain-encoder-binary-recipe", lambda b: ["pretrain-encoder", "--out", b.root / "e.pt",
                                              "-r", b.file("p.yaml", BINARY)],
         lambda b: ("p.yaml",)),
    Case("synth-frames-0", lambda b: ["synth", b.root / "out", "--frames", "0"],
         lambda b: ("frames",)),
    # --- user files that are not text
    Case("slam-binary-recipe", lambda b: ["slam", b.ws, "-r", b.file("r.yaml", BINARY)],
         lambda b: ("r.yaml", "cannot parse")),
    Case("slam-recipe-list", lambda b: ["slam", b.ws, "-r", b.file("l.yaml", "- 1\n")],
         lambda b: ("l.yaml", "mapping")),
    Case("batch-binary", lambda b: ["batch", b.file("b.yaml", BINARY), "--out", b.ws],
         lambda b: ("b.yaml", "cannot parse")),
    Case("batch-missing", lambda b: ["batch", b.root / "none.yaml", "--out", b.ws],
         lambda b: ("none.yaml",)),
    Case("batch-bad-override",
         lambda b: ["batch", _batch_file(b, f"  - name: a\n    source: {b.scene()}\n"
                                            "    overrides: [tracking.iters=-3]\n"), "--out", b.ws],
         lambda b: ("batch.yaml", "tracking.iters")),
    Case("eval-binary-traj",
         lambda b: ["eval", "--out", b.ws / "ext", "--traj", b.file("t.txt", BINARY),
                    "--gt-traj", b.scene() / "groundtruth.txt"], lambda b: ("t.txt",)),
    Case("eval-binary-gt-traj",
         lambda b: ["eval", "--out", b.ws / "ext", "--gt-traj", b.file("g.txt", BINARY),
                    "--traj", b.scene() / "groundtruth.txt"], lambda b: ("g.txt",)),
    Case("eval-ext-align-bogus",
         lambda b: ["eval", "--out", b.ws / "ext", "--traj", b.scene() / "groundtruth.txt",
                    "--gt-traj", b.scene() / "groundtruth.txt", "--set", "eval.align=bogus"],
         lambda b: ("eval.align",)),
    # --- the scan
    Case("scan-random-bytes", lambda b: [_flip_scan(b, "random"), "slam", b.ws][1:],
         lambda b: ("scan.mcap",), failed="slam"),
    Case("scan-truncated", lambda b: [_flip_scan(b, "half"), "slam", b.ws][1:],
         lambda b: ("scan.mcap",), failed="slam"),
    Case("scan-json-channels", lambda b: [_json_channel_scan(b), "slam", b.ws][1:],
         lambda b: ("scan.mcap", "json"), failed="slam"),
    Case("scan-meta-missing-key",
         lambda b: [_write_scan(b, meta={k: v for k, v in _scan_meta(b).items() if k != "K"}),
                    "slam", b.ws][1:], lambda b: ("scan.mcap", METADATA_NAME, "K"),
         failed="slam"),
    Case("scan-meta-not-json",
         lambda b: [_write_scan(b, raw_meta={"format": "{not json"}), "slam", b.ws][1:],
         lambda b: ("scan.mcap", METADATA_NAME), failed="slam"),
    Case("scan-meta-bad-width",
         lambda b: [_write_scan(b, meta={**_scan_meta(b), "width": 0}), "slam", b.ws][1:],
         lambda b: ("scan.mcap", "width"), failed="slam"),
    Case("scan-depth-32fc1",
         lambda b: [_write_scan(b, depth_encoding="32FC1"), "slam", b.ws, *FAST_SETS][1:],
         lambda b: ("scan.mcap", "32FC1"), failed="slam"),
    Case("mesh-scan-random", lambda b: [_flip_scan(b, "random"), "mesh", b.ws][1:],
         lambda b: ("slam",)),
    # --- the manifest
    *[Case(f"{cmd}-manifest-{name}", (lambda c, f: lambda b: [
        f(b), *([c, b.ws] if c != "archive" else [c, b.ws, b.root / "o.tar.zst"])][1:]
    )(cmd, fix), lambda b: ("manifest.json", "damaged manifest"))
      for cmd in ("status", "slam", "archive")
      for name, fix in [
          ("list", lambda b: b.set_manifest([1, 2])),
          ("stages-list", lambda b: b.set_manifest({"stages": []})),
          ("no-status", lambda b: b.set_manifest({"stages": {"ingest": {"key": "k"}}})),
          ("outputs-string", lambda b: b.set_manifest(
              {"stages": {"ingest": {"status": "done", "outputs": "scan.mcap"}}})),
      ]],
    Case("slam-manifest-not-json", lambda b: [b.file("ws/manifest.json", "{"), "slam",
                                              b.ws][1:], lambda b: ("manifest.json",)),
    # --- the workspace path
    Case("ingest-ws-is-file", lambda b: ["ingest", b.scene(), b.file("f", "x")],
         lambda b: ("not a workspace folder",)),
    Case("slam-ws-is-file", lambda b: ["slam", b.file("f", "x")],
         lambda b: ("not a workspace folder",)),
    Case("status-ws-is-file", lambda b: ["status", b.file("f", "x")], lambda b: ("WS",)),
    Case("status-not-a-workspace", lambda b: ["status", _folder(b)],
         lambda b: ("not a workspace",)),
    Case("status-missing", lambda b: ["status", b.root / "missing"],
         lambda b: ("does not exist",)),
    Case("slam-not-ingested", lambda b: [b.set_manifest({"stages": {}}), "slam", b.ws][1:],
         lambda b: ("stage 'ingest' is not run",)),
    # --- click usage
    Case("run-no-args", lambda b: ["run"], lambda b: ("run", "Missing argument")),
    Case("run-three-paths", lambda b: ["run", b.scene(), b.ws, b.ws], lambda b: ("at most",)),
    Case("run-needs-src", lambda b: ["run", b.root / "fresh"], lambda b: ("SRC",)),
    Case("eval-ws-and-out", lambda b: ["eval", b.ws, "--out", b.root / "o"],
         lambda b: ("not both",)),
    Case("verify-dir", lambda b: ["verify", b.ws], lambda b: ("verify", "directory")),
    Case("archive-missing-ws", lambda b: ["archive", b.root / "none", b.root / "o.tar.zst"],
         lambda b: ("does not exist",)),
    # --- archive and verify
    Case("archive-escape-dotdot", lambda b: [_escape_manifest(b, "../../SECRET.txt"),
                                             "archive", b.ws, b.root / "o.tar.zst"][1:],
         lambda b: ("SECRET.txt", "'..'", "not a file inside the workspace")),
    Case("archive-escape-absolute", lambda b: [_escape_manifest(b, str(b.root / "SECRET.txt")),
                                               "archive", b.ws, b.root / "o.tar.zst"][1:],
         lambda b: ("SECRET.txt", "absolute")),
    Case("archive-not-a-workspace", lambda b: ["archive", _folder(b), b.root / "o.tar.zst"],
         lambda b: ("folder", "not a workspace")),
    Case("archive-not-ingested", lambda b: [b.set_manifest({"stages": {}}), "archive", b.ws,
                                            b.root / "o.tar.zst"][1:],
         lambda b: ("stage 'ingest' is not done",)),
    *[Case(f"verify-{how}", (lambda h: lambda b: ["verify", _bad_archive(b, h)])(how),
           (lambda w: lambda b: ("bad.tar.zst", w))(word))
      for how, word in [("flip", ""), ("half", "archive"), ("random", "archive"),
                        ("/etc/passwd", "absolute"), ("../up.txt", ".."),
                        ("a//b.txt", "empty segment"), ("./a.txt", "normalised"),
                        ("a/./b.txt", "normalised")]],
    Case("verify-missing", lambda b: ["verify", b.root / "none.tar.zst"],
         lambda b: ("none.tar.zst",)),
    # --- sources
    Case("ingest-rosbag-yaml", lambda b: ["ingest", _broken_rosbag(b), b.ws, "--format",
                                          "rosbag"], lambda b: ("metadata.yaml",)),
    Case("ingest-truncated-png", lambda b: ["ingest", _truncate_png(b), b.ws, "--force"],
         lambda b: (".png", "truncated PNG"), failed="ingest"),
    Case("ingest-missing-src", lambda b: ["ingest", b.root / "nothing", b.ws],
         lambda b: ("nothing",)),
]


def _snapshot(root: Path, ws: Path) -> dict:
    """(size, mtime) of every file under ``root`` outside ``ws``."""
    out = {}
    for p in root.rglob("*"):
        if p.is_file() and not p.is_relative_to(ws):
            st = p.stat()
            out[str(p)] = (st.st_size, st.st_mtime_ns)
    return out


def _assert_manifest(box: Box, before: bytes | None, failed: str | None) -> None:
    path = box.ws / "manifest.json"
    after = path.read_bytes() if path.exists() else None
    if after == before:
        return
    assert failed is not None, "the manifest changed"
    assert after is not None, "the manifest is gone"
    rec = json.loads(after)["stages"][failed]
    assert rec["status"] == "failed", rec


def test_the_corpus_is_large_and_covers_every_command():
    assert len(CASES) >= 80, len(CASES)
    assert len({c.id for c in CASES}) == len(CASES)
    for cmd in ("synth", "ingest", "slam", "refine", "mesh", "texture", "eval", "run",
                "pretrain-encoder", "status", "batch", "archive", "verify"):
        assert any(c.id.startswith(cmd + "-") for c in CASES), cmd


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_bad_input_is_one_line(case, shared, tmp_path, capsys):
    box = Box(tmp_path, shared)
    args = case.args(box)
    manifest = box.ws / "manifest.json"
    before_manifest = manifest.read_bytes() if manifest.exists() else None
    before_config = (box.ws / "config.yaml").read_bytes()
    before = _snapshot(tmp_path, box.ws)
    code, _, err = run_cli(capsys, *args)
    assert_one_line_error(code, err, *case.needles(box))
    assert _snapshot(tmp_path, box.ws) == before, "written outside the workspace"
    _assert_manifest(box, before_manifest, case.failed)
    if box.ws.is_dir() and case.failed is None:
        assert (box.ws / "config.yaml").read_bytes() == before_config


# --------------------------------------------------------------------------- beyond the corpus
def test_archive_holds_nothing_from_outside(shared, tmp_path, capsys):
    """Both escape forms are refused, and no archive file appears."""
    box = Box(tmp_path, shared)
    secret = box.file("SECRET.txt", "secret")
    for rel in ("../../SECRET.txt", str(secret)):
        ws = tmp_path / "w"
        shutil.rmtree(ws, ignore_errors=True)
        shutil.copytree(box.ws, ws)
        (ws / "ingest" / "SECRET.txt").unlink(missing_ok=True)
        m = json.loads((ws / "manifest.json").read_text())
        m["stages"]["ingest"]["outputs"][rel] = __import__("hashlib").sha256(
            b"secret").hexdigest()
        (ws / "manifest.json").write_text(json.dumps(m))
        code, _, err = run_cli(capsys, "archive", ws, tmp_path / "o.tar.zst")
        assert_one_line_error(code, err, "SECRET.txt")
        assert not (tmp_path / "o.tar.zst").exists()


def test_refused_run_writes_nothing(shared, tmp_path, capsys):
    """`run WS --set ...` against a held lock is refused before config.yaml is rewritten."""
    box = Box(tmp_path, shared)
    before = {p: p.read_bytes() for p in box.ws.rglob("*") if p.is_file() and p.name != ".lock"}
    holder = subprocess.Popen(
        [sys.executable, "-c",
         "import sys,time; from pipeline.workspace import Workspace\n"
         "with Workspace(sys.argv[1]).lock():\n print('locked', flush=True); time.sleep(30)",
         str(box.ws)], stdout=subprocess.PIPE, text=True,
        env=dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path)))
    try:
        assert holder.stdout.readline().strip() == "locked"
        for args in (["run", box.ws, "--set", "tracking.iters=4"],
                     ["slam", box.ws, "--set", "tracking.iters=4"],
                     ["ingest", box.scene(), box.ws, "--force"]):
            code, _, err = run_cli(capsys, *args)
            assert_one_line_error(code, err, "locked", str(box.ws))
    finally:
        holder.kill()
        holder.wait()
    after = {p: p.read_bytes() for p in box.ws.rglob("*") if p.is_file() and p.name != ".lock"}
    assert after == before


def test_an_all_zero_depth_scan_fails_slam(shared, tmp_path, capsys):
    box = Box(tmp_path, shared)
    scene = _zero_depth(box.scene())
    code, _, err = run_cli(capsys, "ingest", scene, box.ws, "--force")
    assert code == 0, err
    code, out, err = run_cli(capsys, "run", box.ws, "--from", "slam", *FAST_SETS)
    assert_one_line_error(code, err, "scan.mcap", "frame 0 has no valid depth")
    stages = box.manifest()["stages"]
    assert stages["slam"]["status"] == "failed" and "refine" not in stages


def test_frames_without_depth_are_skipped_and_counted(shared, tmp_path, capsys):
    box = Box(tmp_path, shared)
    scene = _zero_depth(box.scene(), frames={1})
    assert run_cli(capsys, "ingest", scene, box.ws, "--force")[0] == 0
    code, out, err = run_cli(capsys, "slam", box.ws, *FAST_SETS)
    assert code == 0, err
    assert "frame 1 has no valid depth" in out
    rec = box.manifest()["stages"]["slam"]
    assert rec["status"] == "done" and rec["result"]["frames_no_depth"] == 1
    with open(box.ws / "slam" / "frames.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [r["no_depth"] for r in rows] == ["False", "True", "False"]


def test_under_half_with_depth_fails_slam(shared, tmp_path, capsys):
    box = Box(tmp_path, shared)
    scene = _zero_depth(box.scene(), frames={1, 2})
    assert run_cli(capsys, "ingest", scene, box.ws, "--force")[0] == 0
    code, _, err = run_cli(capsys, "slam", box.ws, *FAST_SETS)
    assert_one_line_error(code, err, "2 of 3 frames have no valid depth")
    assert box.manifest()["stages"]["slam"]["status"] == "failed"


def test_a_wrong_structured_checkpoint_is_skipped(shared, tmp_path, capsys):
    """A checkpoint with a valid .sha256 but no 'slam' state is skipped with a warning."""
    import torch

    from pipeline.io.checkpoints import save_checkpoint
    from pipeline.recipes import load_saved
    from pipeline.stages.slam import stage_config

    box = Box(tmp_path, shared)
    cfg = load_saved(box.ws / "config.yaml", FAST)
    rec = box.manifest()["stages"]["ingest"]
    from pipeline.workspace import Workspace

    ws = Workspace(box.ws)
    key = ws.stage_key("slam", stage_config(cfg), {"scan": rec["outputs"]["scan.mcap"]})
    save_checkpoint(ws.checkpoint_dir("slam", key), 1, {"field": torch.zeros(1)})
    code, out, err = run_cli(capsys, "slam", box.ws, *FAST_SETS)
    assert code == 0, err
    assert "checkpoint has the wrong structure (KeyError" in out
    assert box.manifest()["stages"]["slam"]["status"] == "done"


def test_duplicate_timestamps_and_non_unit_quaternions_warn(shared, tmp_path):
    from pipeline.io.trajectory import read_tum
    from pipeline.sources import tum

    box = Box(tmp_path, shared)
    scene = box.scene()
    lines = (scene / "rgb.txt").read_text().splitlines()
    (scene / "rgb.txt").write_text("\n".join(lines + [lines[-1]]) + "\n")
    with pytest.warns(UserWarning, match="rgb.txt: line .*appears twice"):
        tum.read_list(scene / "rgb.txt")
    gt = box.file("gt.txt", "0 0 0 0 0 0 0 2\n1 0 0 0 0 0 0 1\n")
    for read in (tum.read_groundtruth, read_tum):
        with pytest.warns(UserWarning, match="gt.txt: 1 quaternion.*line 1.*normalised"):
            _, poses = read(gt)
        assert np.allclose(poses[:, :3, :3], np.eye(3))
