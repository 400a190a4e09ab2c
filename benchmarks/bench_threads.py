"""A share on threads: ms per DMPC iteration of one process on 1 and on 2+ threads, by size.

The T-shape job (N = 5, the reproduction's regions) at each size, one share of the whole
grid run as a team (:mod:`inkjet.mpc.team`) of one member and of ``--threads`` members
(``thread_nodes=1``, so the split happens at every size and shows where it stops paying),
alternating, stopped after a fixed number of iterations; medians::

    uv run python benchmarks/bench_threads.py
    uv run python benchmarks/bench_threads.py --sizes 300 1000 --rounds 5
"""

from __future__ import annotations

import argparse
import statistics
from dataclasses import replace

import numpy as np
from inkjet.job import build_library
from inkjet.mpc.dmpc import DistributedMPC
from inkjet.mpc.job_model import build_control_model
from inkjet.mpc.settings import DMPCSettings
from inkjet.resources import available_cores

from common import job_at, machine_line


def ms_per_iteration(model, threads: int, iterations: int) -> float:
    """One layer's solve on ``threads`` members, stopped after ``iterations`` (warm prices)."""
    settings = DMPCSettings.of(model.job.controller)
    settings = replace(settings, max_iterations=iterations, tolerance=0.0)
    dmpc = DistributedMPC(
        model.qp, model.grid, model.regions, model.operator, model.halo, settings,
        threads=threads, thread_nodes=1,  # every size split: the figures show where it pays
    )  # fmt: skip
    inputs = model.layer_inputs(np.zeros(model.grid.n), 0)
    dmpc.solve(inputs)
    result = dmpc.solve(inputs)
    return result.seconds / result.iterations * 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[100, 300, 450, 600, 1000])
    parser.add_argument("--threads", type=int, default=available_cores())
    parser.add_argument("--rounds", type=int, default=3, help="alternating runs per figure")
    args = parser.parse_args()
    print(f"{machine_line()}; one member against {args.threads}, ms per iteration, medians")
    print(
        f"{'size':>6} {'nodes':>10} {'1 thread':>10} {f'{args.threads} threads':>10} {'ratio':>7}"
    )
    for size in args.sizes:
        job = job_at(size, 5)
        model = build_control_model(job, build_library(job))
        iterations = 30 if size < 500 else 8
        runs: dict[int, list[float]] = {1: [], args.threads: []}
        for _ in range(args.rounds):
            for threads in runs:
                runs[threads].append(ms_per_iteration(model, threads, iterations))
        one, many = (statistics.median(runs[t]) for t in runs)
        print(f"{size:>5}² {model.grid.n:>10,} {one:>10.2f} {many:>10.2f} {one / many:>6.2f}×")


if __name__ == "__main__":
    main()
