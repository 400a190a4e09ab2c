"""DMPC in one process from 100 × 100 to 1000 × 1000: time per layer, per iteration, per node.

Closed loop on the T-shape job (N = 5) with the emulated printer; the solver is the
in-process DMPC over one share of the whole grid, i.e. the sweeps of the step model
(:mod:`inkjet.model.sweep`) and the vector work around them. Targets: median ≤ 0.5 s per layer at
100 × 100, and time per node flat (± 30 %) from 100² to 1000²::

    uv run python benchmarks/bench_kernel.py
    uv run python benchmarks/bench_kernel.py --sizes 100 200 --layers 3
"""

from __future__ import annotations

import argparse
import statistics
import time

from inkjet.job import build_library
from inkjet.mpc.dmpc import DistributedMPC
from inkjet.mpc.job_model import build_control_model
from inkjet.plant.emulated import Plant

from common import job_at, machine_line

TARGET_100 = 0.5


def closed_loop(size: int, horizon: int, layers: int) -> tuple[list[float], list[int]]:
    job = job_at(size, horizon)
    library = build_library(job)
    model = build_control_model(job, library)
    dmpc = DistributedMPC.from_model(model)
    plant = Plant.from_job(job, library)
    measured = plant.heights.copy()
    seconds, iterations = [], []
    for layer in range(layers):
        result = dmpc.solve(model.layer_inputs(measured, layer))
        seconds.append(result.seconds)
        iterations.append(result.iterations)
        measured = plant.print_layer(result.u, layer)
    return seconds, iterations


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[100, 200, 400, 1000])
    parser.add_argument("--horizon", type=int, default=5)
    parser.add_argument("--layers", type=int, default=5, help="layers per size (median)")
    args = parser.parse_args()
    print(f"DMPC in one process, N = {args.horizon}, {machine_line()}")
    print(
        f"{'size':>6} {'median s':>9} {'iters':>9} {'ms/iter':>8} "
        f"{'ns/node/iter':>12} {'µs/node/layer':>13} {'wall s':>7}"
    )
    per_node = {}
    for size in args.sizes:
        start = time.perf_counter()
        seconds, iterations = closed_loop(size, args.horizon, args.layers)
        median = statistics.median(seconds)
        per_iteration = sum(seconds) / sum(iterations)
        per_node[size] = median / size**2
        print(
            f"{size:>4}² {median:9.3f} {min(iterations):>4}-{max(iterations):<4} "
            f"{per_iteration * 1e3:8.2f} {per_iteration / size**2 * 1e9:12.1f} "
            f"{per_node[size] * 1e6:13.2f} {time.perf_counter() - start:7.0f}",
            flush=True,
        )
    first, last = args.sizes[0], args.sizes[-1]
    growth = per_node[last] / per_node[first]
    print(f"time per node and layer, {last}² against {first}²: {growth:.2f}×")
    if 100 in per_node:
        median = per_node[100] * 1e4
        verdict = "meets" if median <= TARGET_100 else "MISSES"
        print(f"100×100 median {median:.3f} s per layer: {verdict} the ≤ {TARGET_100:g} s target")


if __name__ == "__main__":
    main()
