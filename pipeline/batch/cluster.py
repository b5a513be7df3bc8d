"""The Dask cluster a batch runs on: an embedded local one, an existing scheduler, or SLURM.

- ``local``: a ``distributed.LocalCluster`` of worker processes with one thread each (torch work
  does not share a process well), as many as ``options.workers`` or the CPU count.
- ``tcp://host:port`` (any Dask address): connect to a running ``dask scheduler``.
- ``slurm``: a ``dask_jobqueue.SLURMCluster`` built from ``options.slurm``; it keeps
  ``options.slurm.jobs`` worker jobs running with ``sbatch``. Each job runs ``processes`` worker
  processes (default: one per core) of ``cores / processes`` threads, and each worker retires
  before the walltime (``--lifetime``, staggered) so a fresh job takes its place.

GPU tasks ask for the ``GPU`` resource (``resources={"GPU": 1}``): workers that may run them must
be started with ``--resources GPU=1`` (the SLURM settings add it when ``gpus`` is set, and the
local cluster when a scan runs on cuda).
"""

from __future__ import annotations

import contextlib
import os
from typing import Iterator

from pipeline.batch.batch_spec import BatchSpec
from pipeline.errors import BatchError

GPU = "GPU"
DEFAULT_WALLTIME = "00:30:00"  # dask-jobqueue's default
_ADDRESS_SCHEMES = ("tcp://", "tls://", "ucx://", "inproc://", "ws://", "wss://")


def walltime_seconds(walltime: str) -> int:
    """SLURM's walltime (``MM``, ``MM:SS``, ``HH:MM:SS``, ``D-HH``, ``D-HH:MM``, ``D-HH:MM:SS``)
    in seconds; BatchError otherwise."""
    days, _, clock = str(walltime).strip().rpartition("-")
    try:
        parts = [int(p) for p in clock.split(":")]
        d = int(days) if days else 0
        if len(parts) > 3 or min(parts + [d]) < 0:
            raise ValueError
    except ValueError:
        raise BatchError(f"options.slurm.walltime: expected [D-]HH:MM:SS, got {walltime!r}") \
            from None
    if days:  # D-HH[:MM[:SS]]
        h, m, sec = parts + [0] * (3 - len(parts))
    else:  # MM, MM:SS or HH:MM:SS
        h, m, sec = ([0] * (3 - len(parts)) + parts) if len(parts) > 1 else (0, parts[0], 0)
    return ((d * 24 + h) * 60 + m) * 60 + sec


def lifetime_args(walltime: str) -> list[str]:
    """``--lifetime`` / ``--lifetime-stagger`` for workers of a job with this walltime: each worker
    retires gracefully (its tasks move, a new job replaces it) before SLURM kills the job. The
    margin is a tenth of the walltime, 2 to 10 minutes; the stagger half of it, so the latest
    worker still ends before the walltime. None for a walltime under 4 minutes."""
    total = walltime_seconds(walltime)
    if total < 240:
        return []
    margin = min(max(total // 10, 120), 600, total // 2)
    return ["--lifetime", f"{total - margin}s", "--lifetime-stagger", f"{margin // 2}s"]


def slurm_kwargs(settings: dict) -> dict:
    """``options.slurm`` -> SLURMCluster keyword arguments: GPUs as ``--gres`` and a resource;
    one single-threaded worker process per core unless ``processes`` is set (torch threads and
    determinism are per process); a worker lifetime below the walltime unless one is given."""
    kw = {k: v for k, v in settings.items() if k not in ("gpus", "jobs")}
    kw.setdefault("cores", 1)
    kw.setdefault("memory", "4GB")
    kw.setdefault("processes", kw["cores"])
    kw.setdefault("walltime", DEFAULT_WALLTIME)
    kw["job_extra_directives"] = list(kw.get("job_extra_directives") or [])
    kw["worker_extra_args"] = list(kw.get("worker_extra_args") or [])
    if "--lifetime" not in kw["worker_extra_args"]:
        kw["worker_extra_args"] += lifetime_args(kw["walltime"])
    gpus = int(settings.get("gpus") or 0)
    if gpus:
        kw["job_extra_directives"].append(f"--gres=gpu:{gpus}")
        per_worker = max(gpus // int(kw["processes"]), 1)
        kw["worker_extra_args"] += ["--resources", f"{GPU}={per_worker}"]
    return kw


def slurm_cluster(settings: dict):
    """A SLURMCluster from ``options.slurm`` (no job is submitted until it is scaled)."""
    from dask_jobqueue import SLURMCluster

    try:
        return SLURMCluster(**slurm_kwargs(settings))
    except (TypeError, ValueError) as e:
        raise BatchError(f"options.slurm: {e}") from None


def _gpu_workers(client) -> int:
    workers = client.scheduler_info().get("workers", {})
    return sum(1 for w in workers.values() if w.get("resources", {}).get(GPU))


@contextlib.contextmanager
def open_client(scheduler: str, spec: BatchSpec, needs_gpu: bool = False) -> Iterator:
    """A connected ``distributed.Client`` for ``scheduler`` (local, an address, or slurm)."""
    from distributed import Client, LocalCluster

    with contextlib.ExitStack() as stack:
        if scheduler == "local":
            n = spec.workers or os.cpu_count() or 1
            environ = dict(os.environ)
            cluster = stack.enter_context(LocalCluster(
                n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None,
                resources={GPU: 1} if needs_gpu else None))
            # LocalCluster leaves OMP_NUM_THREADS=1 (its workers' setting) in this process's
            # environment; processes started from here later would inherit it.
            os.environ.clear()
            os.environ.update(environ)
            client = stack.enter_context(Client(cluster))
        elif scheduler == "slurm":
            cluster = stack.enter_context(slurm_cluster(spec.slurm))
            jobs = int(spec.slurm.get("jobs") or 1)
            # adaptive at a fixed size: a job whose workers retired (--lifetime) is replaced
            cluster.adapt(minimum_jobs=jobs, maximum_jobs=jobs)
            client = stack.enter_context(Client(cluster))
        elif scheduler.startswith(_ADDRESS_SCHEMES):
            try:
                client = stack.enter_context(Client(scheduler, timeout="10s"))
            except OSError as e:
                raise BatchError(f"{scheduler}: cannot reach the Dask scheduler ({e})") from None
            if needs_gpu and not _gpu_workers(client):
                raise BatchError(f"{scheduler}: a scan runs on cuda but no worker offers the GPU "
                                 "resource (start workers with --resources GPU=1)")
        else:
            raise BatchError(f"--scheduler {scheduler}: expected local, slurm or an address "
                             "like tcp://host:8786")
        yield client
