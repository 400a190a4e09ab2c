"""Per-layer solve time of DMPC against CMPC (piqp) and OSQP on the same centralized QP.

* DMPC, in one process, closed loop over the job's 5 layers: median per-layer solve time and
  iterations at 40², 60², 80², 100² (N = 5), and time per node to check linear scaling.
  Target: median ≤ 3 s at 100 × 100.
* CMPC with piqp and OSQP on the first layer's QP at each size, side by side in this run,
  each under a time budget (``--budget``), with the gap between DMPC's cost and piqp's.

Run: ``uv run python benchmarks/bench_controllers.py [--budget 300] [--sizes 40 60 80 100]``.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import scipy.sparse as sp
from bench_kernel import closed_loop
from inkjet.job import build_library
from inkjet.mpc.cmpc import CentralizedMPC
from inkjet.mpc.dmpc import DistributedMPC
from inkjet.mpc.job_model import ControlModel, build_control_model
from inkjet.mpc.problem import LayerData, LayerInputs

from common import job_at, machine_line, within_budget

DMPC_TARGET_SECONDS = 3.0


def first_layer(size: int, horizon: int) -> tuple[ControlModel, LayerInputs]:
    """The job's model and its first layer, printed on the flat substrate."""
    job = job_at(size, horizon)
    model = build_control_model(job, build_library(job))
    return model, model.layer_inputs(np.zeros(model.grid.n), 0)


def piqp_solve(size: int, horizon: int) -> tuple[float, float]:
    model, inputs = first_layer(size, horizon)
    result = CentralizedMPC(model.problem).solve(inputs)
    return result.seconds, true_cost(model, result.x, model.problem.layer_data(inputs))


def osqp_solve(size: int, horizon: int) -> tuple[float, float]:
    import osqp

    model, inputs = first_layer(size, horizon)
    p = model.problem
    data = p.layer_data(inputs)
    start = time.perf_counter()
    constraints = sp.vstack([p.F, sp.identity(p.n_variables)], format="csc")
    solver = osqp.OSQP()
    solver.setup(
        sp.diags(2.0 * p.h_diag, format="csc"),
        data.c,
        constraints,
        np.concatenate([data.z, p.lower]),
        np.concatenate([data.z, p.upper]),
        eps_abs=1e-6,
        eps_rel=1e-6,
        max_iter=20000,
        verbose=False,
    )
    x = solver.solve().x
    return time.perf_counter() - start, true_cost(model, x, data)


def true_cost(model: ControlModel, x: np.ndarray, data: LayerData) -> float:
    """The MPC cost of x's inputs with the states the model predicts (fair to dual methods)."""
    p = model.problem
    return p.cost_of_inputs(np.clip(p.inputs(x), p.lower[-1], p.upper[-1]), data)


def dmpc_closed_loop(size: int, horizon: int) -> tuple[list[float], list[int], float]:
    """Per-layer seconds and iterations over the job, and the cost DMPC reaches on layer 0."""
    seconds, iterations = closed_loop(size, horizon, job_at(size, horizon).part.layers)
    model, inputs = first_layer(size, horizon)
    x = DistributedMPC.from_model(model).solve(inputs).x
    return seconds, iterations, true_cost(model, x, model.problem.layer_data(inputs))


def show(result: tuple[float, float] | None, budget: float) -> str:
    return f"{result[0]:9.2f}" if result else f"{'>' + format(budget, 'g'):>9}"


def ratio(result: tuple[float, float] | None, dmpc_seconds: float) -> str:
    return f"{result[0] / dmpc_seconds:9.1f}" if result else f"{'-':>9}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[40, 60, 80, 100])
    parser.add_argument("--horizon", type=int, default=5)
    parser.add_argument(
        "--budget",
        type=float,
        default=300.0,
        help="seconds allowed for one centralized solve (piqp or OSQP)",
    )
    args = parser.parse_args()
    print(f"controllers, N = {args.horizon}, {machine_line()}")
    print(
        f"{'size':>6} {'DMPC med s':>10} {'iters':>9} {'µs/node':>8} "
        f"{'piqp s':>9} {'OSQP s':>9} {'piqp/DMPC':>9} {'OSQP/DMPC':>9} {'rel gap':>9}"
    )
    per_node = {}
    for size in args.sizes:
        seconds, iterations, dmpc_objective = dmpc_closed_loop(size, args.horizon)
        median = statistics.median(seconds)
        per_node[size] = median / size**2
        piqp = within_budget(piqp_solve, (size, args.horizon), args.budget)
        osqp = within_budget(osqp_solve, (size, args.horizon), args.budget)

        gap = (abs(dmpc_objective - piqp[1]) / abs(piqp[1])) if piqp else float("nan")
        print(
            f"{size:>4}² {median:10.3f} {min(iterations):>4}-{max(iterations):<4} "
            f"{per_node[size] * 1e6:8.1f} {show(piqp, args.budget)} "
            f"{show(osqp, args.budget)} {ratio(piqp, seconds[0])} {ratio(osqp, seconds[0])} "
            f"{gap:9.1e}",
            flush=True,
        )
    first, last = args.sizes[0], args.sizes[-1]
    growth = per_node[last] / per_node[first]
    print(
        f"time per node grows {growth:.2f}× from {first}² to {last}² "
        f"({'linear or better' if growth <= 1.25 else 'faster than linear'})"
    )
    if last == 100:
        verdict = "meets" if per_node[100] * 1e4 <= DMPC_TARGET_SECONDS else "MISSES"
        print(
            f"DMPC 100×100 median {per_node[100] * 1e4:.2f} s/layer: {verdict} the "
            f"≤ {DMPC_TARGET_SECONDS:g} s target"
        )
    print("ratios compare the first layer's solve (cold DMPC prices) with one centralized solve")


if __name__ == "__main__":
    main()
