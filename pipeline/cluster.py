"""The Dask cluster a batch runs on: an embedded local one, an existing scheduler, or SLURM.

- ``local``: a ``distributed.LocalCluster`` of worker processes with one thread each (torch work
  does not share a process well), as many as ``options.workers`` or the CPU count.
- ``tcp://host:port`` (any Dask address): connect to a running ``dask scheduler``.
- ``slurm``: a ``dask_jobqueue.SLURMCluster`` built from ``options.slurm``; it submits
  ``options.slurm.jobs`` worker jobs with ``sbatch``.

GPU tasks ask for the ``GPU`` resource (``resources={"GPU": 1}``): workers that may run them must
be started with ``--resources GPU=1`` (the SLURM settings add it when ``gpus`` is set, and the
local cluster when a scan runs on cuda).
"""

from __future__ import annotations

import contextlib
import os
from typing import Iterator

from pipeline.batch_spec import BatchSpec
from pipeline.errors import BatchError

GPU = "GPU"
_ADDRESS_SCHEMES = ("tcp://", "tls://", "ucx://", "inproc://", "ws://", "wss://")


def slurm_kwargs(settings: dict) -> dict:
    """``options.slurm`` -> SLURMCluster keyword arguments (GPUs as ``--gres`` and a resource)."""
    kw = {k: v for k, v in settings.items() if k not in ("gpus", "jobs")}
    kw.setdefault("cores", 1)
    kw.setdefault("memory", "4GB")
    kw.setdefault("processes", 1)
    kw["job_extra_directives"] = list(kw.get("job_extra_directives") or [])
    kw["worker_extra_args"] = list(kw.get("worker_extra_args") or [])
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
            cluster.scale(jobs=int(spec.slurm.get("jobs") or 1))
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
