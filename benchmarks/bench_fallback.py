"""Halo traffic peer to peer, and through the router when peers cannot reach each other.

Two workers solve the same 100 × 100, N = 5 layers (4 × 4 regions) three ways, round after
round: as peers that link directly (halos skip the router), as peers that cannot reach each
other (gossip off, as behind firewalls: they fall back to the router after
``--fallback-seconds`` and the first layer restarts), and as clients of the router. Printed:
the first layer's wall time with its restarts, and the median time per iteration of the
layers after it::

    uv run python benchmarks/bench_fallback.py
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np
from bench_runtime import Bench, job, scans
from inkjet.mpc.job_model import build_control_model
from inkjet_coordinator.solver import DistributedSolver

CASES = {
    "peers, linked directly": {"INKJET_MODE": "peer"},
    "peers cut off, fall back": {"INKJET_MODE": "peer", "isolated": "1"},
    "clients of the router": {"INKJET_MODE": "client"},
}


def solve(bench: Bench, layers: int) -> tuple[float, int, float]:
    """(first layer's wall seconds, its restarts, median seconds per iteration after it)."""
    config = job(100, 5, (4, 4), 1e-4)
    model = build_control_model(config)
    bench.jobs += 1
    solver = DistributedSolver(
        bench.session, bench.settings.keys, f"fallback{bench.jobs}",
        config.model_dump(mode="json"), model, bench.membership.live, bench.events,
        lambda: False, stall_seconds=60,
    )  # fmt: skip
    try:
        walls, results = [], []
        for layer, scan in enumerate(scans(model, layers)):
            began = time.perf_counter()
            results.append(solver.solve(scan, layer))
            walls.append(time.perf_counter() - began)
    finally:
        solver.close()
    per_iteration = [r.seconds / r.iterations for r in results[1:]]
    return walls[0], results[0].restarts, float(np.median(per_iteration))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--layers", type=int, default=4)
    parser.add_argument("--fallback-seconds", type=float, default=2.0)
    args = parser.parse_args()
    print(f"{os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f} at start")
    isolated = Path(tempfile.mkdtemp(prefix="bench-fallback-")) / "no-gossip.json5"
    isolated.write_text("{ scouting: { gossip: { enabled: false } } }")
    figures: dict[str, list[tuple[float, int, float]]] = {name: [] for name in CASES}
    for round_ in range(args.rounds):
        for name, case in CASES.items():
            os.environ["INKJET_MODE"] = case["INKJET_MODE"]
            os.environ["INKJET_PEER_FALLBACK_SECONDS"] = str(args.fallback_seconds)
            if "isolated" in case:
                os.environ["INKJET_ZENOH_CONFIG"] = str(isolated)
            else:
                os.environ.pop("INKJET_ZENOH_CONFIG", None)
            bench = Bench(2)
            try:
                first, restarts, per_iteration = solve(bench, args.layers)
            finally:
                bench.close()
            figures[name].append((first, restarts, per_iteration))
            print(
                f"  round {round_ + 1}  {name:<26} first layer {first:6.2f} s "
                f"({restarts} restarts), then {per_iteration * 1e3:6.2f} ms per iteration"
            )
    print(f"\nmedians over {args.rounds} rounds (fallback after {args.fallback_seconds:g} s)")
    for name, rows in figures.items():
        first = float(np.median([r[0] for r in rows]))
        per_iteration = float(np.median([r[2] for r in rows]))
        print(f"  {name:<26} first layer {first:6.2f} s, {per_iteration * 1e3:6.2f} ms/iteration")


if __name__ == "__main__":
    main()
