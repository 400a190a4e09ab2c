"""The printer bridge against the plant-sim's emulator: seconds per layer at 1000 × 1000.

Both print the same layers of the same job (drop levels, open-loop pattern): the plant-sim
column is the emulator's print and scan (:meth:`inkjet.plant.emulated.Plant.print_layer`, what
one plant-sim query computes); the bridge column is a bridged layer with the test printer
in a thread of the same process — bitmap and sidecar to the outbox, the test printer's read,
the same emulator print and scan, its CSV export to the inbox, the bridge's read and check.
What the bridge adds to a layer is the bridged layer's time less the test printer's
emulator time of that same layer (paired, so the emulator's own spread on a busy machine
cancels); the plain difference of the two medians is printed too. The parts of the
bridge's cost are timed on their own, and the resampling of a scan at a pitch other than
the grid's. Medians over ``--layers`` layers, after one to warm up::

    uv run python benchmarks/bench_bridge.py
    uv run python benchmarks/bench_bridge.py --size 200 --layers 5
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from inkjet.config import JobConfig, parse_job
from inkjet.job import build_library
from inkjet.mpc.job_model import build_control_model
from inkjet.plant.bitmaps import volumes
from inkjet.plant.bridge import BridgePlant, make_plant
from inkjet.plant.emulated import Plant
from inkjet.plant.scans import Scan, from_grid, on_grid, read, write_array, write_csv
from inkjet.plant.testprinter import TestPrinter

from common import job_at, machine_line

LEVELS = {"volume_pl": 156.25, "max_drops": 6}


def bridged_job(size: int, layers: int, directory: Path) -> JobConfig:
    data = job_at(size).model_dump(mode="json")
    data["plant"]["printer"]["drop_levels_pl"] = LEVELS
    data["plant"] |= {"kind": "bridge", "bridge": {"dir": str(directory)}}
    data["part"]["layers"] = layers
    return parse_job(data)


def timed(function: Callable[[], object]) -> float:
    return timed_result(function)[0]


def timed_result(function: Callable[[], np.ndarray]) -> tuple[float, np.ndarray]:
    start = time.perf_counter()
    result = function()
    return time.perf_counter() - start, result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--size", type=int, default=1000, help="nodes along x and y")
    parser.add_argument("--layers", type=int, default=5, help="layers timed, after one warm-up")
    parser.add_argument(
        "--format", default="csv", choices=["csv", "npy", "tiff"], help="the test printer's scans"
    )
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as folder:
        root = Path(folder)
        job = bridged_job(args.size, args.layers + 1, root)
        model = build_control_model(job, build_library(job))
        grid = model.grid
        emulator = Plant.from_job(job)
        bridge = make_plant(job, "bench")
        assert isinstance(bridge, BridgePlant)
        stop = threading.Event()
        printer = TestPrinter(root, job, args.format)
        thread = threading.Thread(target=printer.run, args=(stop,))
        thread.start()
        sim, bridged, added = [], [], []
        try:
            for layer in range(args.layers + 1):
                pattern = model.open_loop_pattern(layer)
                s, scan = timed_result(lambda: emulator.print_layer(pattern, layer))  # noqa: B023
                b, bridged_scan = timed_result(lambda: bridge.print_layer(pattern, layer))  # noqa: B023
                if layer:
                    sim.append(s)
                    bridged.append(b)
                    added.append(b - printer.print_seconds[-1])
                gap = np.abs(bridged_scan - scan).max()
                assert gap <= 1e-9, f"layer {layer}: the bridge's scan is {gap} mm off"
        finally:
            stop.set()
            thread.join()
        parts = {
            "bitmap + sidecar to the outbox": lambda: bridge.bridge.bitmap.write(
                root / "part" / "p_levels.png", pattern, 0
            ),
            "bitmap read (test printer)": lambda: volumes(root / "part" / "p_levels.png"),
            "CSV export, 17 digits (test printer)": lambda: write_csv(
                root / "part" / "s.csv", from_grid(bridge.heights, grid)
            ),
            "that CSV read and check (bridge)": lambda: on_grid(
                read(root / "part" / "s.csv"), grid, 0.05, "s.csv"
            ),
            "CSV export in µm to 0.1 (as a scanner's)": lambda: write_csv(
                root / "part" / "um.csv", from_grid(bridge.heights, grid, "um"), decimals=1
            ),
            "that µm CSV read and check (bridge)": lambda: on_grid(
                read(root / "part" / "um.csv"), grid, 0.05, "um.csv"
            ),
            ".npy height map written (test printer)": lambda: write_array(
                root / "part" / "s.npy", from_grid(bridge.heights, grid)
            ),
            ".npy read and check (bridge)": lambda: on_grid(
                read(root / "part" / "s.npy"), grid, 0.05, "s.npy"
            ),
        }
        fine = Scan(np.zeros((2 * grid.ny, 2 * grid.nx)), (grid.pitch_x / 2, grid.pitch_y / 2))
        parts["resampling a scan at half the pitch"] = lambda: on_grid(fine, grid, 0.05, "fine")
        part_seconds = {
            name: statistics.median(timed(f) for _ in range(args.layers))
            for name, f in parts.items()
        }
    print(f"# bench_bridge: {args.size} × {args.size} nodes, {machine_line()}")
    print(f"# medians over {args.layers} layers (s per layer), scans as {args.format}\n")
    print("| plant-sim (emulator) | bridge + test printer | difference | bridge adds (paired) |")
    print("|---|---|---|---|")
    s, b = statistics.median(sim), statistics.median(bridged)
    print(f"| {s:.3f} | {b:.3f} | {b - s:.3f} | {statistics.median(added):.3f} |\n")
    print("| part | s |")
    print("|---|---|")
    for name, seconds in part_seconds.items():
        print(f"| {name} | {seconds:.3f} |")


if __name__ == "__main__":
    main()
