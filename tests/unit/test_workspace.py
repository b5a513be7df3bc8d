import json
import multiprocessing as mp

import pytest

from pipeline.errors import WorkspaceLockedError
from pipeline.workspace import Workspace, hash_tree


def _writer(tmp, key):
    (tmp / "scan.mcap").write_text("data")
    return {"frames": 1}


def test_run_stage_records_done_and_skips(tmp_path):
    ws = Workspace(tmp_path / "ws")
    out = ws.run_stage("ingest", {"a": 1}, {"src": "x"}, _writer, log=lambda m: None)
    assert not out.skipped
    rec = ws.record("ingest")
    assert rec["status"] == "done" and rec["result"] == {"frames": 1}
    assert rec["outputs"] == hash_tree(ws.stage_dir("ingest"))
    assert {"wall_s", "cpu_s", "peak_rss_mb", "started", "ended", "code"} <= rec.keys()
    calls = []
    again = ws.run_stage("ingest", {"a": 1}, {"src": "x"},
                         lambda t, k: calls.append(1), log=lambda m: None)
    assert again.skipped and not calls


def test_changed_config_reruns_and_marks_downstream_stale(tmp_path):
    ws = Workspace(tmp_path / "ws")
    ws.run_stage("ingest", {"a": 1}, {}, _writer, log=lambda m: None)
    ws.run_stage("slam", {}, {}, lambda t, k: (t / "trajectory.txt").write_text("1"),
                 log=lambda m: None)

    def other(tmp, key):
        (tmp / "scan.mcap").write_text("different")

    out = ws.run_stage("ingest", {"a": 2}, {}, other, log=lambda m: None)
    assert not out.skipped
    assert ws.record("slam")["status"] == "stale"
    assert (ws.stage_dir("ingest") / "scan.mcap").read_text() == "different"


def test_failure_leaves_old_outputs_and_records_error(tmp_path):
    ws = Workspace(tmp_path / "ws")
    ws.run_stage("ingest", {"a": 1}, {}, _writer, log=lambda m: None)

    def boom(tmp, key):
        (tmp / "scan.mcap").write_text("half")
        raise RuntimeError("disk on fire")

    with pytest.raises(RuntimeError):
        ws.run_stage("ingest", {"a": 2}, {}, boom, log=lambda m: None)
    rec = ws.record("ingest")
    assert rec["status"] == "failed" and "disk on fire" in rec["error"]
    assert (ws.stage_dir("ingest") / "scan.mcap").read_text() == "data"
    assert not list(ws.root.glob(".tmp-*"))


def test_deleted_output_reruns(tmp_path):
    ws = Workspace(tmp_path / "ws")
    ws.run_stage("ingest", {}, {}, _writer, log=lambda m: None)
    (ws.stage_dir("ingest") / "scan.mcap").unlink()
    assert not ws.run_stage("ingest", {}, {}, _writer, log=lambda m: None).skipped


def _hold_lock(root, ready, release):
    ws = Workspace(root)
    with ws.lock():
        ready.set()
        release.wait(20)


def test_second_process_on_locked_workspace_fails(tmp_path):
    ctx = mp.get_context("spawn")
    ready, release = ctx.Event(), ctx.Event()
    p = ctx.Process(target=_hold_lock, args=(tmp_path / "ws", ready, release))
    p.start()
    try:
        assert ready.wait(30)
        ws = Workspace(tmp_path / "ws")
        assert ws.is_locked()
        with pytest.raises(WorkspaceLockedError, match="locked"):
            ws.run_stage("ingest", {}, {}, _writer, log=lambda m: None)
        assert ws.record("ingest") is None
    finally:
        release.set()
        p.join(30)
    assert not Workspace(tmp_path / "ws").is_locked()


def test_status_rows_show_interrupted(tmp_path):
    ws = Workspace(tmp_path / "ws")
    ws.root.mkdir()
    ws.write_manifest({"version": 1, "stages": {"ingest": {"status": "running", "key": "k"}}})
    rows = {r["stage"]: r for r in ws.status_rows()}
    assert rows["ingest"]["status"] == "interrupted"
    assert rows["slam"]["status"] == "-"
    json.loads(ws.manifest_path.read_text())
