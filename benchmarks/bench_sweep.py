"""The sweeps near the core's limit: this tree against a baseline revision, side by side.

Each implementation runs in its own child process, alternating: the baseline in a checkout
of its revision with its own locked environment (``uv sync`` there, which builds its
compiled kernels, or keeps numba for a revision from before them). It prints medians: ns
per band node and iteration of the two sweeps alone (N = 5 lanes) and of a whole DMPC
iteration in one process on one thread (sweeps, vector work and the driver), at each size;
the one-process s/layer at 100² and at the largest size, on all the cores (closed loop,
N = 5; a baseline from before threads has one); and the plant's layer emulation (printer
and scanner) at the largest size beside the solve's::

    uv run python benchmarks/bench_sweep.py
    uv run python benchmarks/bench_sweep.py --baseline 3b4589c --sizes 100 1000 --rounds 3
    uv run python benchmarks/bench_sweep.py --baseline HEAD --precision float32  # this tree's

``--precision`` is this tree's ``controller.sweep_precision``; the baseline's is float64.

The baseline must have this tree's controller API (``DistributedMPC.from_model``,
``DMPCSettings``, ``solve(LayerInputs)``): 51e98a9 or later.
"""

from __future__ import annotations

import argparse
import inspect
import json
import os
import statistics
import subprocess
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent


def sweeps_ns(size: int, repeats: int, precision: str = "float64") -> float:
    """Median ns per node of one adjoint and one forward sweep, 5 lanes, in place."""
    import numpy as np
    from inkjet.job import build_library
    from inkjet.model import sweep as module
    from inkjet.mpc.job_model import build_control_model

    from common import job_at

    job = job_at(size, 5, precision)
    model = build_control_model(job, build_library(job))
    if hasattr(module, "Tile"):
        sweep = model.operator(module.Tile.whole(model.grid))
    else:  # a baseline from before tiles: the band of all rows
        sweep = model.operator(module.Band(model.grid, 0, model.grid.ny))
    rng = np.random.default_rng(0)
    start, volumes = rng.random((model.grid.n, 5)), rng.random((model.grid.n, 5))
    dtype = [sweep.dtype] if precision != "float64" else []  # a baseline has float64 only
    state = module.lane_storage(model.grid.n, 5, *dtype)
    times = []
    for _ in range(repeats):
        state[:] = start
        began = time.perf_counter()
        sweep.adjoint(state, overwrite=True)
        sweep.forward(state, volumes, overwrite=True)
        times.append(time.perf_counter() - began)
    return statistics.median(times) / model.grid.n * 1e9


def dmpc_on(model: Any, threads: int) -> Any:
    """The job's DMPC on ``threads`` threads (0: the cores); a baseline from before a share
    could run on threads has one."""
    from inkjet.mpc.dmpc import DistributedMPC

    if "threads" in inspect.signature(DistributedMPC.from_model).parameters:
        return DistributedMPC.from_model(model, threads=threads or None)
    return DistributedMPC.from_model(model)


def iteration_ns(size: int, iterations: int, threads: int = 1, precision: str = "float64") -> float:
    """ns per node and DMPC iteration over one layer's solve, stopped after ``iterations``."""
    import numpy as np
    from inkjet.job import build_library
    from inkjet.mpc.job_model import build_control_model

    from common import job_at

    job = job_at(size, 5, precision)
    model = build_control_model(job, build_library(job))
    dmpc = dmpc_on(model, threads)
    dmpc.settings = replace(dmpc.settings, max_iterations=iterations, tolerance=0.0)
    inputs = model.layer_inputs(np.zeros(model.grid.n), 0)
    dmpc.solve(inputs)  # compiles, and warms the prices as a closed loop would
    result = dmpc.solve(inputs)
    return result.seconds / result.iterations / model.grid.n * 1e9


def layers(size: int, count: int, threads: int = 0, precision: str = "float64") -> dict:
    """Closed loop: median solve s/layer, and the plant's printer and scanner s/layer."""
    from inkjet.job import build_library
    from inkjet.mpc.job_model import build_control_model
    from inkjet.plant.emulated import Plant

    from common import job_at

    job = job_at(size, 5, precision)
    library = build_library(job)
    model = build_control_model(job, library)
    dmpc = dmpc_on(model, threads)
    plant = Plant.from_job(job, library)
    measured = plant.heights.copy()
    solve, printer, scanner, pattern = [], [], [], []
    for layer in range(count):
        result = dmpc.solve(model.layer_inputs(measured, layer))
        solve.append(result.seconds)
        began = time.perf_counter()
        plant.heights = plant.printer.print_layer(plant.heights, result.u, layer)
        printer.append(time.perf_counter() - began)
        began = time.perf_counter()
        measured = plant.scanner.scan(plant.heights, layer)
        scanner.append(time.perf_counter() - began)
        pattern.append(float(abs(result.u).sum()))
    return {
        "solve": statistics.median(solve),
        "printer": statistics.median(printer),
        "scanner": statistics.median(scanner),
        "pattern": pattern,
    }


def child(task: str, args: list[int], precision: str) -> None:
    functions = {"sweeps": sweeps_ns, "iteration": iteration_ns, "layers": layers}
    extra = {"precision": precision} if precision != "float64" else {}
    print(json.dumps(functions[task](*args, **extra)))


def run(tree: Path, task: str, *args: int, precision: str = "float64") -> object:
    """``task`` in a child process with the environment and package of checkout ``tree``."""
    env = dict(os.environ, PYTHONPATH=f"{tree / 'common' / 'src'}{os.pathsep}{HERE}")
    python = tree / ".venv" / "bin" / "python"
    command = [str(python), __file__, "--child", task, *map(str, args), "--precision", precision]
    out = subprocess.run(command, env=env, check=True, capture_output=True, text=True).stdout
    return json.loads(out.splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument(
        "--baseline",
        default="3b4589c",
        help="git revision to compare with (default: the last numba one)",
    )
    parser.add_argument("--sizes", type=int, nargs="+", default=[100, 1000])
    parser.add_argument("--rounds", type=int, default=3, help="alternating runs per figure")
    parser.add_argument("--layers", type=int, default=5, help="closed-loop layers at 100²")
    parser.add_argument(
        "--big-layers", type=int, default=3, help="closed-loop layers at the largest size"
    )
    parser.add_argument(
        "--precision", default="float64", choices=["float64", "float32"],
        help="this tree's controller.sweep_precision (the baseline's is float64)",
    )  # fmt: skip
    parser.add_argument("--child", nargs="+", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        child(args.child[0], [int(a) for a in args.child[1:]], args.precision)
        return
    with tempfile.TemporaryDirectory() as tmp:
        baseline = Path(tmp) / "baseline"
        git = ["git", "-C", str(ROOT)]
        subprocess.run(
            [*git, "worktree", "add", "-q", "--detach", str(baseline), args.baseline], check=True
        )
        try:
            subprocess.run(["uv", "sync", "--frozen", "-q"], cwd=baseline, check=True)
            compare(args, {"baseline": baseline, "this tree": ROOT})
        finally:
            subprocess.run([*git, "worktree", "remove", "--force", str(baseline)], check=False)


def compare(args: argparse.Namespace, sources: dict[str, Path]) -> None:
    """The figures of each checkout in ``sources``, side by side."""
    from common import machine_line

    print(f"baseline {args.baseline} against this tree ({args.precision} sweeps), {machine_line()}")

    def side_by_side(
        label: str, task: str, *task_args: int, unit: str = "", key: str = ""
    ) -> dict[str, list]:
        """Runs of ``task`` alternating between the sources; prints the medians' line."""
        runs: dict[str, list] = {name: [] for name in sources}
        for _ in range(args.rounds):
            for name, source in sources.items():
                precision = args.precision if name == "this tree" else "float64"
                runs[name].append(run(source, task, *task_args, precision=precision))
        old, new = (statistics.median(r[key] if key else r for r in runs[name]) for name in sources)
        print(f"{label:<44} {old:10.3f} {new:10.3f} {old / new:7.2f}× {unit}", flush=True)
        return runs

    print(f"{'':<44} {'baseline':>10} {'this tree':>10} {'ratio':>8}")
    for size in args.sizes:
        side_by_side(
            f"both sweeps, {size}²", "sweeps", size, 9 if size < 500 else 3, unit="ns/node"
        )
    for size in args.sizes:
        iterations = 40 if size < 500 else 6
        side_by_side(
            f"DMPC iteration, {size}², one thread", "iteration", size, iterations, unit="ns/node"
        )
    loops = side_by_side(
        "solve s/layer, 100², N = 5, closed loop", "layers", 100, args.layers, key="solve"
    )
    patterns = {json.dumps(r["pattern"]) for runs in loops.values() for r in runs}
    print(f"closed-loop patterns {'identical' if len(patterns) == 1 else 'DIFFERENT'}")
    big = max(args.sizes)
    loops = side_by_side(
        f"solve s/layer, {big}², N = 5, closed loop", "layers", big, args.big_layers, key="solve"
    )
    figures = loops["this tree"][-1]
    print(
        f"this tree at {big}², a layer: printer {figures['printer']:.2f} s, scanner "
        f"{figures['scanner']:.2f} s"
    )


if __name__ == "__main__":
    main()
