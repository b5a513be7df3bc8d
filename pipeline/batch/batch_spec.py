"""The batch file (``SCANS.yaml``): which scans to run and how, validated before anything runs.

Layout::

    options:                  # all optional
      retries: 1              # extra tries of a failed task (Dask ``retries=``)
      workers: 2              # local cluster: worker processes (default: the CPU count)
      progress_every: 60      # seconds between progress lines while no scan ends
      slurm:                  # --scheduler slurm: dask-jobqueue SLURMCluster settings
        queue: gpu
        account: myproject
        cores: 8
        memory: 32GB
        walltime: "02:00:00"
        gpus: 1               # adds --gres=gpu:N and gives each worker the GPU resource
        jobs: 4               # SLURM jobs to start
        processes: 1          # worker processes per job
        job_extra_directives: ["--constraint=a100"]
        job_script_prologue: ["source .venv/bin/activate"]
    scans:
      - name: office          # the workspace is ROOT/<name>
        source: data/office   # relative to the batch file's folder
        format: tum           # optional; default: the recipe's
        recipe: synthetic     # optional; default: base
        overrides: ["tracking.iters=4"]
        from: slam            # optional stage range
        to: mesh
        gt_mesh: data/office.ply      # optional ground truth for eval, relative to the batch
        gt_traj: data/office_gt.txt   # file's folder (default: what the source carries)

An unknown key, a missing ``name`` or ``source``, a duplicate name, an unknown stage or a recipe
or override that does not resolve is an error naming the batch file. A source path that does not
exist is not: on a cluster the workers may see other file systems than the submitting machine, so
it fails that scan alone, when it runs (so does a ``gt_mesh`` / ``gt_traj`` that does not exist).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from pipeline.errors import BatchError, PipelineError
from pipeline.recipes import load_recipe
from pipeline.runner import stage_range

TOP_KEYS = ("options", "scans")
OPTION_KEYS = ("retries", "workers", "progress_every", "slurm")
SCAN_KEYS = ("name", "source", "format", "recipe", "overrides", "from", "to", "gt_mesh",
             "gt_traj")
SLURM_KEYS = ("queue", "account", "cores", "memory", "walltime", "gpus", "jobs", "processes",
              "job_extra_directives", "job_script_prologue", "worker_extra_args",
              "log_directory", "local_directory", "python", "interface")
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")


@dataclass(frozen=True)
class ScanSpec:
    """One scan of a batch, as plain data (it travels to the workers)."""

    name: str
    source: str
    recipe: str = "base"
    overrides: tuple[str, ...] = ()
    start: str | None = None
    stop: str | None = None
    gt_traj: str | None = None
    gt_mesh: str | None = None

    def config(self):
        """The scan's resolved config (recipe + overrides)."""
        return load_recipe(self.recipe, self.overrides)

    def stages(self) -> tuple[str, ...]:
        return stage_range(self.start, self.stop)


@dataclass(frozen=True)
class BatchSpec:
    path: Path
    scans: tuple[ScanSpec, ...]
    retries: int = 0
    workers: int | None = None
    progress_every: int = 60
    slurm: dict = field(default_factory=dict)


def _fail(path: Path, problem: str) -> BatchError:
    return BatchError(f"{path}: {problem}")


def _check_keys(path: Path, where: str, data, allowed: tuple[str, ...]) -> dict:
    if not isinstance(data, dict):
        raise _fail(path, f"{where} must be a mapping")
    unknown = sorted(set(map(str, data)) - set(allowed))
    if unknown:
        raise _fail(path, f"{where}: unknown key '{unknown[0]}' (known: {', '.join(allowed)})")
    return data


def _int_option(path: Path, opts: dict, key: str, minimum: int) -> int | None:
    value = opts.get(key)
    if value is None:
        return None
    if not isinstance(value, int) or isinstance(value, bool) or value < minimum:
        raise _fail(path, f"options.{key} must be an integer >= {minimum}, got {value!r}")
    return value


def _overrides(path: Path, where: str, data: dict) -> tuple[str, ...]:
    raw = data.get("overrides") or []
    if not isinstance(raw, list) or not all(isinstance(s, str) and "=" in s for s in raw):
        raise _fail(path, f"{where}.overrides must be a list of KEY=VALUE strings")
    fmt = data.get("format")
    return tuple(raw) + ((f"ingest.format={fmt}",) if fmt else ())


def _recipe(path: Path, value) -> str:
    value = str(value or "base")
    rel = path.parent / value
    return str(rel.resolve()) if value.endswith((".yaml", ".yml")) and rel.exists() else value


def _path(path: Path, value) -> str:
    """A path from the batch file, relative to its folder."""
    p = Path(str(value)).expanduser()
    return str(p if p.is_absolute() else (path.parent / p).resolve())


def _scan(path: Path, i: int, data) -> ScanSpec:
    where = f"scans[{i}]"
    _check_keys(path, where, data, SCAN_KEYS)
    for key in ("name", "source"):
        if not data.get(key):
            raise _fail(path, f"{where}: missing '{key}'")
    name = str(data["name"])
    if not _NAME.match(name):
        raise _fail(path, f"{where}: name '{name}' must be a plain folder name "
                          "(letters, digits, '.', '_', '-')")
    where = f"{where} ({name})"
    gt = {k: _path(path, data[k]) for k in ("gt_traj", "gt_mesh") if data.get(k)}
    spec = ScanSpec(name, _path(path, data["source"]), _recipe(path, data.get("recipe")),
                    _overrides(path, where, data), data.get("from"), data.get("to"), **gt)
    try:
        spec.stages()
        spec.config()
    except PipelineError as e:
        raise _fail(path, f"{where}: {e}") from None
    return spec


def load_batch(path: str | Path) -> BatchSpec:
    """Read and validate a batch file; a BatchError names the file and the problem."""
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text())
    except FileNotFoundError:
        raise _fail(path, "no such batch file") from None
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as e:
        raise _fail(path, f"cannot parse batch file ({str(e).splitlines()[0]})") from None
    _check_keys(path, "the batch file", data, TOP_KEYS)
    opts = _check_keys(path, "options", data.get("options") or {}, OPTION_KEYS)
    slurm = _check_keys(path, "options.slurm", opts.get("slurm") or {}, SLURM_KEYS)
    scans = data.get("scans")
    if not isinstance(scans, list) or not scans:
        raise _fail(path, "'scans' must be a non-empty list")
    specs = tuple(_scan(path, i, s) for i, s in enumerate(scans))
    seen: set[str] = set()
    for s in specs:
        if s.name in seen:
            raise _fail(path, f"scan name '{s.name}' appears twice")
        seen.add(s.name)
    return BatchSpec(path, specs, _int_option(path, opts, "retries", 0) or 0,
                     _int_option(path, opts, "workers", 1),
                     _int_option(path, opts, "progress_every", 1) or 60, dict(slurm))
