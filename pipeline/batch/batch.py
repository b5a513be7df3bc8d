"""``spslam-pipeline batch``: many scans on a Dask distributed cluster, one workspace each.

Each scan's task runs ``spslam-pipeline run`` for its stage range in ``ROOT/<name>`` in a child
process of the worker (:mod:`pipeline.batch.scan_process`): native libraries run on a main
thread, torch
settings and memory are per scan, and a child that crashes fails its scan only. A rerun skips
current stages and resumes interrupted ones through that workspace's manifest. A scan's chain is
split into tasks by the resources its stages need: with ``device: cuda`` the stages that run the
scene model on the device (slam, refine, mesh, texture, eval) form one task submitted with
``resources={"GPU": 1}``; ingest stays a CPU task. Only plain data (the :class:`ScanSpec`, paths
as strings) travels to the workers.

A scan's failure is recorded with its one-line error, the child's exit status and the tail of
its log, and the others go on; a failed task is tried again ``options.retries`` times (Dask
``retries=``). At the end ``ROOT/batch_summary.md`` and ``ROOT/batch_summary.json`` list every
scan's status, ATE and F1 (from ``eval/metrics.json``), the slam stage's scan verdict (ok /
suspect / failed, with its reason and flagged frames, from the manifest: no ground truth needed),
compute time (from its manifest), exit status and error; the Markdown lists the scans to look at
(verdict suspect or failed) first.
"""

from __future__ import annotations

import json
import time
import uuid
from dataclasses import asdict
from pathlib import Path
from typing import Any, Callable

from pipeline.batch.batch_spec import BatchSpec, ScanSpec
from pipeline.batch.cluster import GPU, open_client
from pipeline.batch.scan_process import describe_exit
from pipeline.errors import PipelineError
from pipeline.workspace import Workspace, atomic_write_text

# Stages that run the scene model on cfg.device; with cuda they need a GPU worker.
DEVICE_STAGES = ("slam", "refine", "mesh", "texture", "eval")


class ScanFailed(PipelineError):
    """A scan's chain failed on a worker; the message is its one-line error, with the child
    process's exit status (negative: the signal that killed it) and the tail of its output."""

    def __init__(self, message: str, exit_status: int | None = None,
                 log_tail: tuple[str, ...] = ()):
        super().__init__(message)
        self.exit_status = exit_status
        self.log_tail = tuple(log_tail)


def segments(stages: tuple[str, ...], device: str) -> list[tuple[tuple[str, ...], dict | None]]:
    """Split a stage range into consecutive tasks of equal resource needs."""
    out: list[tuple[list[str], dict | None]] = []
    for stage in stages:
        res = {GPU: 1} if device.startswith("cuda") and stage in DEVICE_STAGES else None
        if out and out[-1][1] == res:
            out[-1][0].append(stage)
        else:
            out.append(([stage], res))
    return [(tuple(s), r) for s, r in out]


def _one_line(e: BaseException) -> str:
    text = str(e) if isinstance(e, PipelineError) else f"{type(e).__name__}: {e}"
    return (text.strip().splitlines() or [type(e).__name__])[0]


def read_metrics(ws: Workspace) -> dict:
    """ATE (m) and F1 (%) from the workspace's eval metrics, when present."""
    path = ws.artifact("eval", "metrics")
    try:
        m = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    out = {}
    if m.get("ate"):
        out["ate_rmse_m"] = m["ate"].get("rmse")
    if m.get("reconstruction"):
        out["f1_pct"] = m["reconstruction"].get("f1_pct")
    return out


def read_verdict(ws: Workspace) -> dict:
    """The slam stage's scan verdict as ``{verdict, verdict_reason, flagged_frames}``, when done."""
    try:
        rec = ws.read_manifest()["stages"].get("slam", {})
    except PipelineError:
        return {}
    health = rec.get("result", {}).get("health") if rec.get("status") == "done" else None
    if not health:
        return {}
    return {"verdict": health["verdict"], "verdict_reason": health["reason"],
            "flagged_frames": list(health["flagged_frames"])}


def compute_seconds(ws: Workspace, stages: tuple[str, ...]) -> float | None:
    """Wall seconds the done stages of ``stages`` took when they ran (from the manifest), so a
    rerun that skips them still shows what they cost."""
    try:
        recs = ws.read_manifest()["stages"]
    except PipelineError:
        return None
    walls = [recs[s].get("wall_s") or 0.0 for s in stages
             if recs.get(s, {}).get("status") == "done"]
    return round(sum(walls), 3) if walls else None


def run_segment(scan: dict, root: str, stages: tuple[str, ...], prev: dict | None = None) -> dict:
    """Worker task: run ``stages`` of one scan's chain in ``root/<name>`` in a child process (see
    :mod:`pipeline.batch.scan_process`). Raises ScanFailed with the child's exit status and log
    tail.
    ``prev`` is the result of the scan's previous task (it orders the tasks)."""
    from pipeline.batch.scan_process import run_child, run_command

    t0 = time.perf_counter()
    spec = ScanSpec(**scan)
    ws = Workspace(Path(root) / spec.name)
    if stages[0] == "ingest" and not Path(spec.source).exists():
        raise ScanFailed(f"{spec.source}: no such source recording")
    cmd = run_command(spec.source, ws.root, stages[0], stages[-1], spec.recipe, spec.overrides,
                      spec.gt_traj, spec.gt_mesh)
    res = run_child(cmd, ws.log_path("batch"))
    if res.exit_status != 0:
        raise ScanFailed(res.error, exit_status=res.exit_status, log_tail=res.log_tail)
    batch_s = (prev or {}).get("batch_s", 0.0) + time.perf_counter() - t0
    return {"wall_s": compute_seconds(ws, spec.stages()), "batch_s": round(batch_s, 3),
            "exit_status": 0, **read_metrics(ws), **read_verdict(ws)}


def submit_scan(client, scan: ScanSpec, root: Path, retries: int) -> list:
    """Submit a scan's tasks, each depending on the one before; returns their futures."""
    device = scan.config().device
    futures: list = []
    tag = uuid.uuid4().hex[:8]
    for stages, res in segments(scan.stages(), device):
        futures.append(client.submit(run_segment, asdict(scan), str(root), stages,
                                     futures[-1] if futures else None,
                                     key=f"{scan.name}-{stages[0]}-{tag}", retries=retries,
                                     resources=res, pure=False))
    return futures


def _row(scan: ScanSpec, root: Path, future) -> dict:
    row: dict[str, Any] = {"name": scan.name, "workspace": str(root / scan.name), "status": "done",
           "ate_rmse_m": None, "f1_pct": None, "verdict": None, "verdict_reason": "",
           "flagged_frames": [], "wall_s": None, "batch_s": None,
           "exit_status": None, "error": "", "log_tail": []}
    if future.status == "finished":
        row.update(future.result())
        return row
    try:
        exc = future.exception() if future.status == "error" else None
        error = _one_line(exc) if exc is not None else future.status
    except Exception as e:  # a cancelled or lost task: its state is the error
        exc, error = None, _one_line(e)
    row.update(status="failed", error=error, exit_status=getattr(exc, "exit_status", None),
               log_tail=list(getattr(exc, "log_tail", ())))
    return row


def _executing(dask_worker) -> list:
    """Worker side: the keys of the tasks this worker is executing now (not those queued)."""
    return [ts.key for ts in dask_worker.state.executing]


def _running(client, tasks: list[list]) -> int:
    keys = {f.key for futures in tasks for f in futures}
    try:
        busy = client.run(_executing)
    except Exception:  # progress only: never fail the batch over it
        return 0
    return sum(1 for ks in busy.values() for k in ks if k in keys)


def _progress(client, tasks: dict, rows: dict) -> str:
    pending = [fs for name, fs in tasks.items() if name not in rows]
    done = sum(r["status"] == "done" for r in rows.values())
    return (f"{done} done, {_running(client, pending)} running, {len(rows) - done} failed, "
            f"{len(tasks) - len(rows)} left")


def run_batch(spec: BatchSpec, root: Path, scheduler: str = "local",
              echo: Callable[[str], None] = print) -> list[dict]:
    """Run every scan of ``spec`` under ``root``; write and return the summary rows.

    Prints a line as each scan ends, and one every ``options.progress_every`` seconds while none
    does."""
    from distributed import wait

    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    needs_gpu = any(s.config().device.startswith("cuda") for s in spec.scans)
    t0 = time.perf_counter()
    with open_client(scheduler, spec, needs_gpu) as client:
        echo(f"batch: {len(spec.scans)} scans on {scheduler}")
        tasks = {s.name: submit_scan(client, s, root, spec.retries) for s in spec.scans}
        last = {fs[-1]: s for s, fs in zip(spec.scans, tasks.values(), strict=True)}
        rows: dict[str, dict] = {}
        while len(rows) < len(last):
            open_ = [f for f, s in last.items() if s.name not in rows]
            try:
                finished = wait(open_, spec.progress_every, return_when="FIRST_COMPLETED").done
            except TimeoutError:
                finished = set()
            for fut in finished:
                scan = last[fut]
                rows[scan.name] = row = _row(scan, root, fut)
                tail = f": {row['error']}" if row["error"] else ""
                echo(f"batch: {scan.name} {row['status']}{tail} | {_progress(client, tasks, rows)}")
            if not finished:
                echo(f"batch: {_progress(client, tasks, rows)} "
                     f"({time.perf_counter() - t0:.0f} s)")
    ordered = [rows[s.name] for s in spec.scans]
    write_summary(root, ordered, time.perf_counter() - t0)
    return ordered


def _fmt(value, scale: float = 1.0, digits: int = 2) -> str:
    return "" if value is None else f"{value * scale:.{digits}f}"


def summary_markdown(rows: list[dict], wall_s: float) -> str:
    lines = [f"# Batch summary\n\n{sum(r['status'] == 'done' for r in rows)} of {len(rows)} "
             f"scans done in {wall_s:.1f} s. Time is the compute time of the scan's stages "
             "(from its manifest, also when a rerun skipped them).\n",
             "| scan | status | verdict | ATE RMSE (cm) | F1 (%) | time (s) | error |",
             "|---|---|---|---:|---:|---:|---|"]
    for r in rows:
        err = r["error"].replace("|", "\\|")
        lines.append(f"| {r['name']} | {r['status']} | {r.get('verdict') or ''} | "
                     f"{_fmt(r['ate_rmse_m'], 100)} | {_fmt(r['f1_pct'])} | "
                     f"{_fmt(r['wall_s'], digits=1)} | {err} |")
    lines += _to_look_at(rows)
    for r in rows:
        if r["status"] != "done" and r.get("log_tail"):
            how = "" if r.get("exit_status") is None else f", {describe_exit(r['exit_status'])}"
            lines += ["", f"## {r['name']}: the end of its log{how}", "", "```",
                      *r["log_tail"], "```"]
    return "\n".join(lines) + "\n"


def _to_look_at(rows: list[dict]) -> list[str]:
    """Markdown lines naming the scans whose verdict is failed, then suspect, with the reason and
    the flagged frames (the first 20)."""
    bad = [r for v in ("failed", "suspect") for r in rows if r.get("verdict") == v]
    if not bad:
        return []
    lines = ["", f"## Scans to look at ({len(bad)} of {len(rows)})", ""]
    for r in bad:
        ids = r.get("flagged_frames") or []
        more = f", ... ({len(ids)} in all)" if len(ids) > 20 else ""
        lines.append(f"- **{r['name']}** ({r['verdict']}): {r['verdict_reason']}; frames "
                     f"{', '.join(str(i) for i in ids[:20])}{more}")
    return lines


def write_summary(root: Path, rows: list[dict], wall_s: float) -> None:
    """``ROOT/batch_summary.json`` and ``.md``, written atomically."""
    data = {"scans": rows, "wall_s": round(wall_s, 3),
            "done": sum(r["status"] == "done" for r in rows),
            "failed": sum(r["status"] != "done" for r in rows),
            "verdicts": {v: sum(r.get("verdict") == v for r in rows)
                         for v in ("ok", "suspect", "failed")}}
    atomic_write_text(root / "batch_summary.json", json.dumps(data, indent=2) + "\n")
    atomic_write_text(root / "batch_summary.md", summary_markdown(rows, wall_s))
