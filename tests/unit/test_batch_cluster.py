"""The SLURM job script a batch file configures, and the split of a chain into tasks."""

from pipeline.batch import segments
from pipeline.batch_spec import load_batch
from pipeline.cluster import slurm_cluster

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
