"""Fewer DMPC iterations per layer: the price steps of ``controller.dual_step`` side by side.

Every method of :mod:`inkjet.mpc.price_step` — ``bb`` (the paper's eq. 19),
``nonmonotone-bb``, ``nesterov`` and ``scaled-bb`` (the default) — prints the same parts in
closed loop (one process, one share of the whole grid, the emulated printer of the job's
seed), at the tray's pitch (0.0423 × 0.0847 mm, ``bench_tray.py``), ~20 × 20 nodes per
region, Λ = 1e-4, prices warm-started from layer to layer:

1. **iterations per layer** (the figure: they do not depend on the machine) on the T-shape
   and on an STL cone (radius 0.35 of the bed's narrow side, one layer per 0.03 mm of
   height, so it narrows to a tip on the last layer), at 200², 500² and 1000², N = 1, 3, 5;
   median and max over the layers, and the time per iteration beside them;
2. **accuracy**: on grids small enough for CMPC (Clarabel, N > 1; piqp, N = 1), on the
   exact lifted model, each method solves the QPs of one closed loop's layers (the
   default's scans, each method warm-started by its own previous layer) and its pattern's
   cost, errors by the model, is set against CMPC's optimum: (J_DMPC − J_CMPC) / J_CMPC;
   with each ``controller.sweep_precision`` of ``--precisions``.

::

    uv run python benchmarks/bench_dual.py                      # everything, about half an hour
    uv run python benchmarks/bench_dual.py --sizes 200 --horizons 5 --methods bb scaled-bb
    uv run python benchmarks/bench_dual.py --sizes --gap-sizes 30   # the accuracy only
    uv run python benchmarks/bench_dual.py --sizes --gap-sizes 30 --precisions float64 float32
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import statistics
import tempfile
import typing
from pathlib import Path

from bench_tray import TRAY
from inkjet.config import DualStep, JobConfig, SweepPrecision
from inkjet.job import build_library
from inkjet.mpc.cmpc import CentralizedMPC
from inkjet.mpc.dmpc import DistributedMPC
from inkjet.mpc.job_model import build_control_model
from inkjet.mpc.problem import LayerInputs
from inkjet.mpc.settings import DMPCSettings
from inkjet.plant.emulated import Plant
from inkjet.printing.reproduce import NODES_PER_REGION_SIDE

from common import machine_line

METHODS: tuple[DualStep, ...] = typing.get_args(DualStep)
PRECISIONS: tuple[SweepPrecision, ...] = typing.get_args(SweepPrecision)
SHAPES = ("T-shape", "cone")
LAYER_MM = 0.03


def part(shape: str, size: int, layers: int, folder: Path) -> dict:
    """The job's part: the built-in T, or a cone sliced from an STL made for the bed."""
    if shape == "T-shape":
        return {"shape": "t-shape", "layers": layers}
    import trimesh

    narrow = size * min(TRAY["pitch_mm"])
    path = folder / f"cone-{size}-{layers}.stl"
    if not path.exists():
        cone = trimesh.creation.cone(radius=0.35 * narrow, height=layers * LAYER_MM, sections=96)
        cone.export(path)
    return {"shape": str(path), "layers": layers}


def job(
    shape: str, size: int, horizon: int, layers: int, method: DualStep, folder: Path, **model
) -> JobConfig:
    side = max(1, round(size / NODES_PER_REGION_SIDE))
    return JobConfig.model_validate(
        {
            "name": f"dual-{shape}-{size}-{horizon}-{method}",
            "compare_open_loop": False,
            "grid": {"nx": size, "ny": size, "pitch_mm": TRAY["pitch_mm"]},
            "part": part(shape, size, layers, folder),
            "model": model,
            "controller": {"horizon": horizon, "regions": [side, side], "dual_step": method},
        }
    )


def closed_loop(config: JobConfig) -> tuple[list[LayerInputs], list[int], list[float]]:
    """The job's print with its DMPC: each layer's inputs, iterations and s per iteration."""
    library = build_library(config)
    model = build_control_model(config, library)
    dmpc = DistributedMPC.from_model(model)
    plant = Plant.from_job(config, library)
    measured = plant.heights.copy()
    inputs, iterations, per_iteration = [], [], []
    for layer in range(config.part.layers):
        inputs.append(model.layer_inputs(measured, layer))
        result = dmpc.solve(inputs[-1])
        iterations.append(result.iterations)
        per_iteration.append(result.seconds / result.iterations)
        measured = plant.print_layer(result.u, layer)
    return inputs, iterations, per_iteration


def show_iterations(args: argparse.Namespace, folder: Path) -> dict:
    print(
        f"\n1. Iterations per layer: closed-loop DMPC, tray pitch {TRAY['pitch_mm']} mm, "
        f"~{NODES_PER_REGION_SIDE}² nodes per region, Λ = 1e-4, one process"
    )
    counts: dict[tuple[str, int, int, str], list[int]] = {}
    for size in args.sizes:
        layers = args.layers if size < 1000 else args.large_layers
        for shape in SHAPES:
            for horizon in args.horizons:
                print(f"  {shape}, {size}², N = {horizon}, {layers} layers:", flush=True)
                for method in args.methods:
                    config = job(shape, size, horizon, layers, method, folder)
                    _, iterations, per_iteration = closed_loop(config)
                    counts[(shape, size, horizon, method)] = iterations
                    print(
                        f"    {method:>15}: median {statistics.median(iterations):5.1f}, "
                        f"max {max(iterations):4d}  ({', '.join(map(str, iterations))}); "
                        f"{1e3 * statistics.median(per_iteration):7.1f} ms per iteration",
                        flush=True,
                    )
    return counts


def show_summary(counts: dict, args: argparse.Namespace) -> None:
    if not counts:
        return
    print("\n   median (max) iterations per layer, all sizes' layers together:")
    print(f"    {'':>10} {'N':>3} " + " ".join(f"{m:>16}" for m in args.methods))
    for shape in SHAPES:
        for horizon in args.horizons:
            cells = []
            for method in args.methods:
                every = [i for s in args.sizes for i in counts.get((shape, s, horizon, method), [])]
                cells.append(f"{statistics.median(every):>9.1f} ({max(every):>3d})")
            print(f"    {shape:>10} {horizon:>3} " + " ".join(f"{c:>16}" for c in cells))


def show_gaps(args: argparse.Namespace, folder: Path) -> None:
    print(
        "\n2. Accuracy: (J_DMPC − J_CMPC) / J_CMPC on the same layer QPs, exact lifted model "
        "(model.lift_tolerance 0), the default's closed loop, at each Λ of --gap-tolerances"
    )
    for size in args.gap_sizes:
        for shape in SHAPES:
            for horizon in args.horizons:
                config = job(
                    shape, size, horizon, args.gap_layers, "scaled-bb", folder, lift_tolerance=0.0
                )
                inputs, _, _ = closed_loop(config)
                model = build_control_model(config)
                problem = model.problem
                cmpc = CentralizedMPC(problem, config.controller.cmpc_solver)
                optima = [cmpc.solve(layer).objective for layer in inputs]
                print(f"  {shape}, {size}², N = {horizon}, {args.gap_layers} layers:", flush=True)
                for method, tolerance, precision in itertools.product(
                    args.methods, args.gap_tolerances, args.precisions
                ):
                    settings = dataclasses.replace(
                        DMPCSettings.of(config.controller), dual_step=method, tolerance=tolerance
                    )
                    controller = config.controller.model_copy(update={"sweep_precision": precision})
                    swept = build_control_model(
                        config.model_copy(update={"controller": controller})
                    )
                    dmpc = DistributedMPC(
                        swept.qp, swept.grid, swept.regions, swept.operator, swept.halo, settings
                    )
                    gaps, iterations = [], []
                    for layer, optimum in zip(inputs, optima, strict=True):
                        result = dmpc.solve(layer)
                        assert result.x is not None and optimum is not None
                        data = problem.layer_data(layer)
                        cost = problem.cost_of_inputs(problem.inputs(result.x), data)
                        gaps.append((cost - optimum) / optimum)
                        iterations.append(result.iterations)
                    print(
                        f"    {method:>15}, Λ = {tolerance:g}, {precision}: "
                        f"gap max {max(gaps):9.2e}, "
                        f"min {min(gaps):9.2e}; "
                        f"iterations {', '.join(map(str, iterations))}",
                        flush=True,
                    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="*", default=[200, 500, 1000])
    parser.add_argument("--horizons", type=int, nargs="+", default=[1, 3, 5])
    parser.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    parser.add_argument("--layers", type=int, default=5, help="layers below 1000²")
    parser.add_argument("--large-layers", type=int, default=3, help="layers at 1000² and up")
    parser.add_argument("--gap-sizes", type=int, nargs="*", default=[30])
    parser.add_argument("--gap-layers", type=int, default=3)
    parser.add_argument("--gap-tolerances", type=float, nargs="+", default=[1e-4])
    parser.add_argument(
        "--precisions", nargs="+", default=["float64"], choices=PRECISIONS,
        help="the DMPC's sweep precisions the gaps are measured in",
    )  # fmt: skip
    args = parser.parse_args()
    print(f"bench_dual: {machine_line()}; methods {', '.join(args.methods)}")
    with tempfile.TemporaryDirectory(prefix="bench-dual-") as folder:
        counts = show_iterations(args, Path(folder))
        show_summary(counts, args)
        show_gaps(args, Path(folder))


if __name__ == "__main__":
    main()
