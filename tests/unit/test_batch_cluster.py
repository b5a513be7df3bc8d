"""The SLURM job script a batch file configures, and the split of a chain into tasks."""

from pipeline.batch.batch import segments
from pipeline.batch.batch_spec import load_batch
from pipeline.batch.cluster import slurm_cluster

SLURM_YAML = """
options:
  slurm:
    queue: gpu-long
    account: slam
    cores: 8
    memory: 32GB
    walltime: "03:30:00"
    gpus: 2
    processes: 2
    job_extra_directives: ["--constraint=a100"]
scans:
  - {name: office, source: data/office}
"""


def test_slurm_job_script_from_the_batch_file(tmp_path):
    path = tmp_path / "scans.yaml"
    path.write_text(SLURM_YAML)
    spec = load_batch(path)
    cluster = slurm_cluster(spec.slurm)  # renders only: nothing is submitted without scale()
    try:
        lines = cluster.job_script().splitlines()
    finally:
        cluster.close()
    directives = [ln for ln in lines if ln.startswith("#SBATCH")]
    for want in ("-p gpu-long", "-A slam", "--cpus-per-task=8", "-t 03:30:00", "--gres=gpu:2",
                 "--constraint=a100"):
        assert f"#SBATCH {want}" in directives, (want, directives)
    assert any(d.startswith("#SBATCH --mem=") for d in directives)
    worker = next(ln for ln in lines if "dask_worker" in ln or "dask worker" in ln)
    assert "--resources GPU=1" in worker and "--nworkers 2" in worker


def test_cpu_job_script_asks_for_no_gpu(tmp_path):
    path = tmp_path / "scans.yaml"
    path.write_text(SLURM_YAML.replace("    gpus: 2\n", ""))
    cluster = slurm_cluster(load_batch(path).slurm)
    try:
        script = cluster.job_script()
    finally:
        cluster.close()
    assert "--gres" not in script and "GPU=" not in script


def test_segments_put_device_stages_on_gpu_workers():
    stages = ("ingest", "slam", "refine", "mesh", "texture", "eval")
    assert segments(stages, "cpu") == [(stages, None)]
    assert segments(stages, "cuda") == [(("ingest",), None), (stages[1:], {"GPU": 1})]
    assert segments(("slam", "mesh"), "cuda:1") == [(("slam", "mesh"), {"GPU": 1})]


class _RecordingClient:
    """Stands in for distributed.Client: records what would be submitted."""

    def __init__(self):
        self.calls = []

    def submit(self, fn, *args, **kwargs):
        self.calls.append((args, kwargs))
        return f"future-{len(self.calls)}"


def test_cuda_scans_ask_for_the_gpu_resource(tmp_path):
    from pipeline.batch.batch import submit_scan
    from pipeline.batch.batch_spec import ScanSpec

    client = _RecordingClient()
    scan = ScanSpec("s", str(tmp_path), overrides=("device=cuda",))
    futures = submit_scan(client, scan, tmp_path, retries=2)
    assert futures == ["future-1", "future-2"]
    (a1, k1), (a2, k2) = client.calls
    assert a1[2] == ("ingest",) and k1["resources"] is None and a1[3] is None
    assert a2[2][0] == "slam" and k2["resources"] == {"GPU": 1} and a2[3] == "future-1"
    assert k1["retries"] == k2["retries"] == 2
    assert isinstance(a1[0], dict) and a1[0]["name"] == "s"  # plain data travels
    cpu = _RecordingClient()
    submit_scan(cpu, ScanSpec("s", str(tmp_path)), tmp_path, retries=0)
    assert [k["resources"] for _, k in cpu.calls] == [None]


def _worker_line(yaml_text: str, tmp_path) -> str:
    path = tmp_path / "scans.yaml"
    path.write_text(yaml_text)
    cluster = slurm_cluster(load_batch(path).slurm)
    try:
        lines = cluster.job_script().splitlines()
    finally:
        cluster.close()
    return next(ln for ln in lines if "dask_worker" in ln or "dask worker" in ln)


def test_slurm_defaults_one_thread_per_process_and_a_lifetime(tmp_path):
    """cores: 8 without processes: 8 single-threaded workers (torch threads are per process),
    each retiring (staggered) before the 03:30:00 walltime kills the job."""
    worker = _worker_line(SLURM_YAML.replace("    processes: 2\n", ""), tmp_path)
    assert "--nworkers 8" in worker and "--nthreads 1" in worker, worker
    words = worker.split()
    life = int(words[words.index("--lifetime") + 1].rstrip("s"))
    stagger = int(words[words.index("--lifetime-stagger") + 1].rstrip("s"))
    assert 0 < stagger and life + stagger < 3.5 * 3600 and life > 3 * 3600
    # a lifetime the batch file sets is kept as it is
    own = SLURM_YAML.replace("    processes: 2\n", '    worker_extra_args: ["--lifetime", "55m"]\n')
    words = _worker_line(own, tmp_path).split()
    assert words.count("--lifetime") == 1 and words[words.index("--lifetime") + 1] == "55m"


def test_walltime_parsing():
    import pytest

    from pipeline.batch.cluster import lifetime_args, walltime_seconds
    from pipeline.errors import BatchError

    assert walltime_seconds("02:00:00") == 7200 and walltime_seconds("30") == 1800
    assert walltime_seconds("10:30") == 630 and walltime_seconds("1-12") == 36 * 3600
    assert walltime_seconds("1-00:30") == 24 * 3600 + 1800
    assert lifetime_args("00:30:00") == ["--lifetime", "1620s", "--lifetime-stagger", "90s"]
    assert lifetime_args("00:03:00") == []
    with pytest.raises(BatchError, match="walltime"):
        walltime_seconds("two hours")


def test_batch_summary_lists_the_scans_to_look_at(tmp_path):
    import json

    from pipeline.batch.batch import write_summary

    def row(name, verdict, reason="", frames=(), status="done"):
        return {"name": name, "status": status, "ate_rmse_m": None, "f1_pct": None,
                "verdict": verdict, "verdict_reason": reason, "flagged_frames": list(frames),
                "wall_s": 1.0, "error": "", "log_tail": []}

    rows = [row("a", "ok", "no frame of 9 flagged"),
            row("b", "suspect", "1 of 9 frames flagged (off_map 1)", [4]),
            row("c", None, status="failed"),
            row("d", "failed", "30 of 40 frames flagged (loss_spike 30)", range(10, 40))]
    write_summary(tmp_path, rows, 3.0)
    data = json.loads((tmp_path / "batch_summary.json").read_text())
    assert data["verdicts"] == {"ok": 1, "suspect": 1, "failed": 1}
    md = (tmp_path / "batch_summary.md").read_text()
    assert "| a | done | ok |" in md and "| c | failed |  |" in md
    look = md.split("## Scans to look at (2 of 4)\n\n")[1].splitlines()
    assert look[0].startswith("- **d** (failed): 30 of 40 frames flagged (loss_spike 30); "
                              "frames 10, 11,") and look[0].endswith("29, ... (30 in all)")
    assert look[1] == "- **b** (suspect): 1 of 9 frames flagged (off_map 1); frames 4"
    write_summary(tmp_path, rows[:1], 1.0)
    assert "Scans to look at" not in (tmp_path / "batch_summary.md").read_text()
