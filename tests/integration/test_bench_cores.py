"""The thread-scaling benchmark (bench/bench_cores.py) writes one row per kind of work."""

import json
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))

import bench_cores


def test_every_kind_is_measured_and_written(tmp_path):
    threads = torch.get_num_threads()
    assert bench_cores.main(["--repeats", "1", "--out", str(tmp_path)]) == 0
    assert torch.get_num_threads() == threads  # restored
    res = json.loads(next(tmp_path.glob("cores-*.json")).read_text())
    rows = res["results"]
    assert [r["work"] for r in rows] == list(bench_cores.kinds())
    for r in rows:
        assert r["sequential_ms"] > 0 and r["parallel_ms"] > 0
        assert abs(r["speedup"] / (r["sequential_ms"] / r["parallel_ms"]) - 1) < 0.05
    assert "| matmul 256x256 | compute-bound |" in next(tmp_path.glob("cores-*.md")).read_text()
