"""How much a second thread buys on this machine, by kind of work.

The SLAM loop's ray groups (``slam.ray_groups``) run one group per thread. What that gains depends
on whether the machine's cores can each do the work at full speed: on a machine whose two
vCPUs share one physical core's arithmetic units, compute-bound work (matrix products, the
decoders) gains nothing from a second thread while latency-bound work (random gathers, the table
lookups) still does. Per kind of work, one torch thread each: the time for two units of work
done one after the other, and done by two threads at once; speedup = sequential / parallel
(2.0 is two full cores). Results go to ``bench/results/cores-<date>-<host>.json`` and ``.md``.

Run on a quiet machine.

    python bench/bench_cores.py
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from benchlib import HERE, write_results


def _repeat(n: int, fn):
    """One unit of work: ``fn`` n times."""
    def unit():
        for _ in range(n):
            fn()
    return unit


def _chain(y: torch.Tensor, n: int):
    """n small elementwise steps on ``y`` (each a dispatch of a few microseconds)."""
    def unit():
        z = y
        for _ in range(n):
            z = z * 1.0001 + 0.0001
    return unit


def kinds() -> dict:
    """Name -> (what it stands for, one unit of work)."""
    g = torch.Generator().manual_seed(0)
    a, w = torch.randn(8704, 32, generator=g), torch.randn(32, 32, generator=g)
    big = torch.randn(256, 256, generator=g)
    table = torch.randn(5_000_000, 8, generator=g)
    rows = torch.randint(0, 5_000_000, (200_000,), generator=g)
    x = torch.randn(1_000_000, generator=g)
    return {
        "decoder-sized matmul (8704x32 @ 32x32)": ("the decoders' layers",
                                                   _repeat(200, lambda: a @ w)),
        "matmul 256x256": ("compute-bound", _repeat(200, lambda: big @ big)),
        "exp of 1M floats": ("vectorised elementwise", _repeat(30, lambda: torch.exp(x))),
        "random row gather (5M x 8 table)": ("the table lookups: latency-bound",
                                             _repeat(50, lambda: table.index_select(0, rows))),
        "small elementwise ops (22k floats)": ("per-op overhead, holds the GIL",
                                               _chain(torch.randn(22_016, generator=g), 1000)),
    }


def measure(fn, repeats: int) -> tuple[float, float]:
    """(best sequential seconds for two units, best parallel seconds for two units)."""
    pool = ThreadPoolExecutor(2)
    seq, par = [], []
    fn()
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        fn()
        seq.append(time.perf_counter() - t)
        t = time.perf_counter()
        list(pool.map(lambda _: fn(), range(2)))
        par.append(time.perf_counter() - t)
    pool.shutdown()
    return min(seq), min(par)


def _table(rows: list[dict]) -> str:
    out = [f"Two threads against one, torch {torch.__version__}, one torch thread per worker; "
           "best of the repeats.", "",
           "| work | stands for | 2 units one after the other ms | 2 units on 2 threads ms | "
           "speedup |", "|---|---|---|---|---|"]
    for r in rows:
        out.append(f"| {r['work']} | {r['about']} | {r['sequential_ms']} | {r['parallel_ms']} | "
                   f"{r['speedup']} |")
    return "\n".join(out) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", type=Path, default=HERE / "results")
    args = ap.parse_args(argv)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    rows = []
    try:
        for name, (about, fn) in kinds().items():
            seq, par = measure(fn, args.repeats)
            rows.append({"work": name, "about": about, "sequential_ms": round(seq * 1e3, 1),
                         "parallel_ms": round(par * 1e3, 1), "speedup": round(seq / par, 2)})
            print(rows[-1], flush=True)
    finally:
        torch.set_num_threads(threads)
    write_results(args.out, "cores-", "cores", "", rows, _table, cpu=platform.processor(),
                  logical_cpus=torch.get_num_threads())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
