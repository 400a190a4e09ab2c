"""A large bed end to end on a local cluster: set-up, solve per layer, each process's memory.

The job is the T-shape scaled to the bed, DMPC with N = 5 on 10 × 10 regions. The script
starts ``inkjet cluster up`` in a scratch directory, submits the job with ``inkjet submit``,
fetches the result with ``inkjet result``, reads each service's VmHWM from
/proc/PID/status before ``inkjet cluster down``, and prints the figures::

    uv run python benchmarks/bench_bed.py                       # 1000 × 1000 on 2 workers
    uv run python benchmarks/bench_bed.py --size 200 --workers 4 --regions 4
    uv run python benchmarks/bench_bed.py --size 200 --regions 4 --in-process
    uv run python benchmarks/bench_bed.py --size 3000x2000 --regions 30x20  # nx × ny

Set-up is the coordinator's measure from assigning the regions to every share's ready
message: the workers build their sweeps.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

INKJET = str(Path(sys.executable).with_name("inkjet"))


def pair(text: str) -> tuple[int, int]:
    """``"1000"`` → (1000, 1000), ``"3000x2000"`` → (3000, 2000): along x, then y."""
    x, _, y = text.partition("x")
    return int(x), int(y or x)


def job(args: argparse.Namespace) -> dict:
    (nx, ny), (px, py) = args.size, args.regions
    return {
        "name": f"bed-{nx}x{ny}",
        "grid": {"nx": nx, "ny": ny},
        "part": {"shape": "t-shape", "layers": args.layers},
        "compare_open_loop": args.open_loop,
        "controller": {"kind": "dmpc", "horizon": args.horizon, "regions": [px, py]},
    }


def peak_rss_gb(pid: int) -> float:
    """VmHWM of a process: its peak resident memory."""
    status = Path(f"/proc/{pid}/status").read_text()
    kb = int(re.search(r"^VmHWM:\s+(\d+) kB", status, re.MULTILINE).group(1))
    return kb / 2**20


def run(args: argparse.Namespace, where: Path) -> dict:
    env = dict(os.environ, INKJET_LOG_LEVEL="INFO")

    def inkjet(*words: str, capture: bool = False) -> str:
        done = subprocess.run(
            [INKJET, *words], cwd=where, env=env, check=True, text=True,
            stdout=subprocess.PIPE if capture else None,
        )  # fmt: skip
        return done.stdout if capture else ""

    spec = where / "job.yaml"
    spec.write_text(yaml.safe_dump(job(args)))
    inkjet("cluster", "up", "--workers", str(args.workers), "--worker-mode", args.mode)
    state = json.loads((where / ".inkjet" / "cluster.json").read_text())
    try:
        start = time.perf_counter()
        job_id = inkjet("submit", str(spec), capture=True).split()[0]
        inkjet("result", job_id, "--out", str(where / "result"))
        wall = time.perf_counter() - start
        memory = {name: peak_rss_gb(pid) for name, pid in state["processes"].items()}
    finally:
        inkjet("cluster", "down")
    coordinator_log = (where / ".inkjet" / "logs" / "coordinator.log").read_text()
    setups = [float(s) for s in re.findall(r"shares ready in ([\d.]+) s", coordinator_log)]
    metrics = json.loads((where / "result" / "metrics.json").read_text())
    tiles = [
        f"{log.stem}: {found.group(0)}"
        for log in sorted((where / ".inkjet" / "logs").glob("worker*.log"))
        for found in re.finditer(r"tile rows .* nodes\)", log.read_text())
    ]
    return {"wall": wall, "memory": memory, "setup": setups, "metrics": metrics, "tiles": tiles}


def run_in_process(args: argparse.Namespace, where: Path) -> dict:
    """The same job by ``inkjet print`` in one process; its peak RSS from the kernel."""
    spec = where / "job.yaml"
    spec.write_text(yaml.safe_dump(job(args)))
    start = time.perf_counter()
    subprocess.run([INKJET, "print", str(spec), "--out", str(where / "result")], check=True)
    wall = time.perf_counter() - start
    peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 2**20  # kB → GB
    metrics = json.loads((where / "result" / "metrics.json").read_text())
    return {
        "wall": wall,
        "memory": {"inkjet print": peak},
        "setup": [0.0],
        "metrics": metrics,
        "tiles": [],
    }


def report(args: argparse.Namespace, figures: dict) -> None:
    where = "in one process" if args.in_process else f"{args.workers} workers"
    (nx, ny), (px, py) = args.size, args.regions
    print(
        f"{nx} × {ny} ({nx * ny:,} nodes), N = {args.horizon}, "
        f"{px} × {py} regions, {where}, {args.layers} layers, "
        f"{args.mode} mode; "
        f"{os.cpu_count()} cores"
    )
    print(f"  end to end (submit → result files)  {figures['wall']:8.1f} s")
    if not args.in_process:
        print(f"  set-up (assign → every share ready) {figures['setup'][0]:8.1f} s")
        for tile in figures["tiles"]:
            print(f"  {tile}")
    dmpc = figures["metrics"]["dmpc"]
    print(f"  {'layer':>5} {'iterations':>10} {'solve s':>9} {'converged':>9}")
    for layer in dmpc["layers"]:
        print(
            f"  {layer['layer']:>5} {layer['iterations']:>10} {layer['seconds']:>9.2f} "
            f"{layer['converged']!s:>9}"
        )
    print(f"  median solve per layer              {dmpc['median_layer_seconds']:8.2f} s")
    print("  peak RSS (VmHWM) per process:")
    for name, gb in sorted(figures["memory"].items()):
        print(f"    {name:<12} {gb:6.2f} GB")
    print(f"    {'all':<12} {sum(figures['memory'].values()):6.2f} GB")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--size", type=pair, default=(1000, 1000), help="nodes along x and y: 1000, or 3000x2000"
    )
    parser.add_argument("--workers", type=int, default=2, help="region workers to start")
    parser.add_argument(
        "--regions", type=pair, default=(10, 10), help="regions along x and y: 10, or 30x20"
    )
    parser.add_argument("--horizon", type=int, default=5, help="prediction horizon N")
    parser.add_argument("--layers", type=int, default=3, help="layers to print")
    parser.add_argument(
        "--mode",
        choices=["client", "peer"],
        default="client",
        help="Zenoh mode of the workers: client (all traffic through the router) or peer "
        "(workers exchange halos directly, the router introduces them)",
    )
    parser.add_argument("--open-loop", action="store_true", help="also print open loop beside DMPC")
    parser.add_argument(
        "--in-process", action="store_true", help="run the job by `inkjet print`, no cluster"
    )
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench-bed-") as where:
        runner = run_in_process if args.in_process else run
        report(args, runner(args, Path(where)))


if __name__ == "__main__":
    main()
