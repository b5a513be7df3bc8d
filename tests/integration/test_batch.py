"""``spslam-pipeline batch``: scans on a local Dask cluster, failure isolation, a rerun that does
no work, and an external ``dask scheduler`` / ``dask worker`` pair."""

import json
import logging
import os

import yaml

from tests.helpers import assert_one_line_error, run_cli, tiny_scene
from tests.integration.test_run_chain import FAST


def _stages(ws):
    return json.loads((ws / "manifest.json").read_text())["stages"]


def _batch_file(tmp_path, scans, **options):
    path = tmp_path / "scans.yaml"
    path.write_text(yaml.safe_dump({"options": options, "scans": scans}))
    return path


def _scan(name, source, **extra):
    return {"name": name, "source": str(source), "recipe": "synthetic", "overrides": FAST, **extra}


def test_batch_isolates_a_failure_and_rerun_does_no_work(tmp_path, capsys):
    good = [tiny_scene(tmp_path, frames=4, name=n) for n in ("a", "b")]
    bad = tiny_scene(tmp_path, frames=4, name="c")
    sorted((bad / "depth").iterdir())[1].write_bytes(b"not a png at all")
    # b stops after slam: a stage range per scan, and a shorter test
    spec = _batch_file(tmp_path, [_scan("a", good[0]), _scan("b", good[1], to="slam"),
                                  _scan("c", bad)], workers=2, retries=1)
    root = tmp_path / "out"
    environ = dict(os.environ)
    code, out, err = run_cli(capsys, "batch", spec, "--out", root)
    assert_one_line_error(code, err, "1 scan(s) failed", "c")
    # the embedded cluster leaves no worker settings (OMP_NUM_THREADS=1) in this process: later
    # subprocesses would run with other thread counts and other floating-point sums
    assert dict(os.environ) == environ
    summary = json.loads((root / "batch_summary.json").read_text())
    rows = {r["name"]: r for r in summary["scans"]}
    assert [rows[n]["status"] for n in "abc"] == ["done", "done", "failed"]
    assert "cannot decode image" in rows["c"]["error"] and rows["a"]["error"] == ""
    assert rows["a"]["ate_rmse_m"] is not None and rows["a"]["wall_s"] > 0
    assert rows["a"]["f1_pct"] is not None  # synth's mesh.ply: ground truth the source carries
    assert rows["c"]["exit_status"] == 2 and rows["c"]["log_tail"]  # the child's CLI error exit
    assert rows["b"]["ate_rmse_m"] is None  # no eval stage in b's range
    for n in "ab":  # the verdict needs no eval stage: it is the slam stage's
        health = _stages(root / n)["slam"]["result"]["health"]
        assert rows[n]["verdict"] == health["verdict"] in ("ok", "suspect", "failed")
        assert rows[n]["flagged_frames"] == health["flagged_frames"]
    assert rows["c"]["verdict"] is None
    assert sum(summary["verdicts"].values()) == 2
    md = (root / "batch_summary.md").read_text()
    assert "| c | failed |" in md and "cannot decode image" in md
    assert "2 done" in out
    first = {n: _stages(root / n) for n in "ab"}
    assert all(first["a"][s]["status"] == "done" for s in ("ingest", "slam", "mesh", "eval"))
    assert sorted(first["b"]) == ["ingest", "slam"] and first["b"]["slam"]["status"] == "done"
    code, out, err = run_cli(capsys, "batch", spec, "--out", root)
    assert code == 2
    assert {n: _stages(root / n) for n in "ab"} == first  # the rerun did no work
    again = {r["name"]: r for r in json.loads((root / "batch_summary.json").read_text())["scans"]}
    assert again["a"]["wall_s"] == rows["a"]["wall_s"]  # the compute time, not the rerun's


class _WorkerDeaths(logging.Handler):
    """Collects what distributed logs about worker processes that died or were restarted (the
    nannies of a LocalCluster log in this process)."""

    WORDS = ("killed by", "exited with status", "restarting", "died", "killedworker", "malloc",
             "heap")

    def __init__(self):
        super().__init__(logging.DEBUG)
        self.lines = []

    def emit(self, record):
        msg = record.getMessage()
        if any(w in msg.lower() for w in self.WORDS) and "signal 15" not in msg:  # 15: shutdown
            self.lines.append(msg)


def test_batch_runs_mesh_and_texture_in_child_processes(tmp_path, capsys):
    """Two scans through mesh, texture and eval on the embedded cluster: every stage runs in a
    child process's main thread (clean_mesh refuses any other thread), no worker aborts, and the
    ground truth comes from the batch file's gt_mesh / gt_traj (relative to it) or, for a synth
    scene, from its source."""
    scenes = [tiny_scene(tmp_path, frames=4, name=n) for n in ("a", "b")]
    gt = tmp_path / "gt"
    gt.mkdir()
    (scenes[0] / "mesh.ply").rename(gt / "a.ply")  # a's source carries no mesh any more
    (scenes[0] / "groundtruth.txt").rename(gt / "a_traj.txt")  # nor ground-truth poses
    spec = _batch_file(tmp_path, [_scan("a", scenes[0], gt_mesh="gt/a.ply",
                                        gt_traj="gt/a_traj.txt"), _scan("b", scenes[1])],
                       workers=2)
    root = tmp_path / "out"
    deaths = _WorkerDeaths()
    logger = logging.getLogger("distributed")
    logger.addHandler(deaths)
    try:
        code, out, err = run_cli(capsys, "batch", spec, "--out", root)
    finally:
        logger.removeHandler(deaths)
    assert code == 0, out + err
    assert deaths.lines == []
    rows = {r["name"]: r for r in json.loads((root / "batch_summary.json").read_text())["scans"]}
    for name in "ab":
        assert rows[name]["status"] == "done" and rows[name]["exit_status"] == 0, rows[name]
        assert rows[name]["f1_pct"] is not None and rows[name]["ate_rmse_m"] is not None
        stages = _stages(root / name)
        assert all(stages[s]["status"] == "done" for s in ("mesh", "texture", "eval"))
        log = (root / name / "logs" / "batch.log").read_text()
        assert "run: mesh" in log and "run: texture" in log  # the child's output
    metrics = json.loads((root / "a" / "eval" / "metrics.json").read_text())
    assert metrics["inputs"]["gt_mesh_from"] == "argument" and metrics["warnings"] == []
    assert metrics["reconstruction"]["protocol"]["gt_culling"]["cameras"] == 4
    b = json.loads((root / "b" / "eval" / "metrics.json").read_text())
    assert b["inputs"]["gt_mesh_from"] == "source"


def test_batch_records_a_scan_whose_child_is_killed(tmp_path, capsys):
    """The child of one scan dies by SIGKILL in its slam stage: that scan is failed with its exit
    status and log tail, the other finishes, the batch exits non-zero."""
    import signal
    import threading
    import time

    scenes = [tiny_scene(tmp_path, frames=4, name=n) for n in ("quick", "slow")]
    slow = _scan("slow", scenes[1], to="slam")
    slow["overrides"] = FAST + ["mapping.iters_first=1000000"]  # never ends on its own
    spec = _batch_file(tmp_path, [_scan("quick", scenes[0], to="slam"), slow], workers=2)
    root = tmp_path / "out"
    killed = []

    def kill_slow():
        manifest, deadline = root / "slow" / "manifest.json", time.time() + 120
        while time.time() < deadline:
            try:
                rec = json.loads(manifest.read_text())["stages"].get("slam", {})
            except (OSError, ValueError):
                rec = {}
            if rec.get("status") == "running":  # the child's pid, in its slam stage
                assert rec["pid"] != os.getpid()
                os.kill(rec["pid"], signal.SIGKILL)
                killed.append(rec["pid"])
                return
            time.sleep(0.05)

    watcher = threading.Thread(target=kill_slow)
    watcher.start()
    code, out, err = run_cli(capsys, "batch", spec, "--out", root)
    watcher.join()
    assert killed
    assert_one_line_error(code, err, "1 scan(s) failed", "slow")
    rows = {r["name"]: r for r in json.loads((root / "batch_summary.json").read_text())["scans"]}
    assert rows["quick"]["status"] == "done"
    assert rows["slow"]["status"] == "failed" and rows["slow"]["exit_status"] == -9
    assert "killed by signal 9 (SIGKILL)" in rows["slow"]["error"]
    assert any("slam" in ln for ln in rows["slow"]["log_tail"])
    md = (root / "batch_summary.md").read_text()
    assert "## slow: the end of its log, killed by signal 9 (SIGKILL)" in md


def test_batch_file_errors_name_the_file(tmp_path, capsys):
    scene = tmp_path / "nowhere"
    cases = [
        ({"scans": [_scan("a", scene, colour="x")]}, "unknown key 'colour'"),
        ({"scans": [{"name": "a"}]}, "missing 'source'"),
        ({"scans": [_scan("a", scene), _scan("a", scene)]}, "appears twice"),
        ({"scans": [_scan("a/b", scene)]}, "plain folder name"),
        ({"scans": [_scan("a", scene, to="paint")]}, "unknown stage"),
        ({"scans": [_scan("a", scene, overrides=["tracking.nope=1"])]}, "nope"),
        ({"scans": [_scan("a", scene)], "options": {"retries": -1}}, "options.retries"),
        ({"scans": []}, "non-empty list"),
    ]
    for data, needle in cases:
        path = tmp_path / "bad.yaml"
        path.write_text(yaml.safe_dump(data))
        code, out, err = run_cli(capsys, "batch", path, "--out", tmp_path / "o")
        assert_one_line_error(code, err, str(path), needle)
    path.write_text(yaml.safe_dump({"scans": [_scan("a", scene)]}))
    code, out, err = run_cli(capsys, "batch", path, "--out", tmp_path / "o",
                             "--scheduler", "carrier-pigeon")
    assert_one_line_error(code, err, "carrier-pigeon")


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_for_workers(address: str, n: int, procs, timeout: float = 60.0) -> None:
    import time

    from distributed import Client

    deadline = time.time() + timeout
    while time.time() < deadline:
        assert all(p.poll() is None for p in procs), "dask scheduler or worker exited early"
        try:
            with Client(address, timeout="2s") as c:
                if len(c.scheduler_info()["workers"]) >= n:
                    return
        except OSError:
            pass
        time.sleep(0.5)
    raise AssertionError(f"no {n} worker(s) at {address} after {timeout} s")


def test_batch_on_an_external_scheduler(tmp_path, capsys):
    import os
    import subprocess
    import sys
    from pathlib import Path

    repo = Path(__file__).resolve().parents[2]
    env = dict(os.environ, PYTHONPATH=str(repo), OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    address = f"tcp://127.0.0.1:{_free_port()}"
    dask = [sys.executable, "-m", "dask"]
    procs = []
    try:
        procs.append(subprocess.Popen(
            [*dask, "scheduler", "--host", "127.0.0.1", "--port",
             address.rsplit(":", 1)[1], "--no-dashboard"], env=env, cwd=repo,
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        procs.append(subprocess.Popen(
            [*dask, "worker", address, "--nthreads", "1",
             "--nworkers", "1", "--no-dashboard"], env=env, cwd=repo,
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        _wait_for_workers(address, 1, procs)
        scene = tiny_scene(tmp_path, frames=4, name="x")
        spec = _batch_file(tmp_path, [_scan("x", scene, to="slam")], progress_every=1)
        code, out, err = run_cli(capsys, "batch", spec, "--out", tmp_path / "out",
                                 "--scheduler", address)
        assert code == 0, err
        assert _stages(tmp_path / "out" / "x")["slam"]["status"] == "done"
        assert "1 of 1 scans done" in out
        assert "batch: 0 done, 1 running, 0 failed, 1 left (" in out  # a progress line
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


def test_batch_reports_an_unreachable_scheduler(tmp_path, capsys):
    spec = _batch_file(tmp_path, [_scan("x", tmp_path)])
    address = f"tcp://127.0.0.1:{_free_port()}"
    code, out, err = run_cli(capsys, "batch", spec, "--out", tmp_path / "out",
                             "--scheduler", address)
    assert_one_line_error(code, err, address, "cannot reach")
