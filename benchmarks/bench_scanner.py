"""The emulated scanner: how long one layer's scan takes, from 100 × 100 to 1000 × 1000.

A scan samples the heights along every profile, adds the noise, quantisation and dropouts
of the default :class:`~inkjet.plant.scanner.ScannerConfig`, and fills the nodes no point fell
on. Each size is scanned once to warm up, then timed over ``--runs`` layers (median)::

    uv run python benchmarks/bench_scanner.py
    uv run python benchmarks/bench_scanner.py --sizes 100 --runs 9
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
from inkjet.config import ScannerConfig
from inkjet.model.grid import Grid
from inkjet.plant.scanner import Scanner

from common import machine_line


def scan_seconds(size: int, runs: int) -> list[float]:
    """Seconds per scan of a random 0–0.1 mm surface on size × size nodes, one per layer."""
    grid = Grid(size, size)
    scanner = Scanner(grid, ScannerConfig(), seed=0)
    heights = np.random.default_rng(0).uniform(0.0, 0.1, grid.n)
    scanner.scan(heights, 0)
    seconds = []
    for layer in range(1, runs + 1):
        start = time.perf_counter()
        scanner.scan(heights, layer)
        seconds.append(time.perf_counter() - start)
    return seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[100, 200, 400, 1000])
    parser.add_argument("--runs", type=int, default=5, help="timed scans per size (median)")
    args = parser.parse_args()
    print(f"one scan, default scanner, {machine_line()}")
    print(f"{'size':>6} {'median ms':>10} {'min ms':>8} {'max ms':>8} {'ns/node':>8}")
    for size in args.sizes:
        seconds = scan_seconds(size, args.runs)
        median = statistics.median(seconds)
        print(
            f"{size:>5}² {median * 1e3:10.1f} {min(seconds) * 1e3:8.1f} "
            f"{max(seconds) * 1e3:8.1f} {median / size**2 * 1e9:8.0f}"
        )


if __name__ == "__main__":
    main()
