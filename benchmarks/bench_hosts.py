"""Between hosts (network namespaces): latency's cost per DMPC iteration, cut-to-reassign time.

The cluster of ``tests/netns.py``: router, coordinator, plant-sim and the workers each on a
host of its own (a network namespace on a veth link), mutual TLS. Needs root.

* **Latency**: each worker reaches the router through the delaying relay on its own host
  (``delay_relay.py``), at ℓ = 0 (relay only), 1 and 5 ms one way; the coordinator is
  beside the router (no delay). A small DMPC job runs at each ℓ, in rounds on one cluster
  (the relays' delay changed between jobs, so the machine's load drifts alike for all),
  and the median time per iteration (each layer's solve time over its iterations, the
  first layer left out; then the median over rounds) is compared with
  ``docs/scaling.md``'s model: the ℓ = 0 run plus k · ℓ.
* **Cuts**: with a lease of ``--lease-ms``, a worker holding regions is cut off (its switch
  port down) while a job runs, ``--cuts`` times; each time, how long until the coordinator
  logged it gone, and until it logged the assignment without it, against 2 × the lease.

::

    sudo uv run python benchmarks/bench_hosts.py                 # both parts
    sudo uv run python benchmarks/bench_hosts.py --cuts 0 --latencies 0 5
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

from inkjet.config import JobConfig

from common import machine_line

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from helpers import layers_of, wait_until
from netns import NetnsCluster, netns_cluster, unavailable

K = 2  # link traversals on an iteration's critical path (docs/scaling.md)


def latency_job(size: int, layers: int) -> dict:
    """The default T-shape at ``size`` × ``size``, DMPC alone."""
    data = JobConfig().model_dump(mode="json")
    data.update(name="hosts-latency", compare_open_loop=False)
    data["grid"].update(nx=size, ny=size)
    data["part"]["layers"] = layers
    return JobConfig.model_validate(data).model_dump(mode="json")


def cut_job(layers: int) -> dict:
    return JobConfig.model_validate(
        {
            "name": "hosts-cut",
            "grid": {"nx": 12, "ny": 12},
            "part": {"shape": "square", "layers": layers},
            "controller": {"regions": [2, 2], "horizon": 2},
            "compare_open_loop": False,
        }
    ).model_dump(mode="json")


def run(c: NetnsCluster, config: dict) -> str:
    job_id = c.client.call("submit", config=config)[0]["job_id"]
    wait_until(lambda: state(c, job_id) != "running", f"job {job_id}", 1800, 0.5)
    return job_id


def state(c: NetnsCluster, job_id: str) -> str:
    return c.client.call("status", job_id=job_id)[0]["job"]["status"]


def per_iteration(c: NetnsCluster, job_id: str) -> tuple[float, float]:
    """(median seconds per iteration over the layers after the first, median iterations)."""
    layers = layers_of(c.client.call("result", job_id=job_id)[1], "dmpc")[1:]
    times = [float(layer["seconds"]) / int(layer["iterations"]) for layer in layers]
    return statistics.median(times), statistics.median(int(x["iterations"]) for x in layers)


def latencies(args: argparse.Namespace) -> None:
    config = latency_job(args.size, args.layers)
    print(
        f"latency: T-shape {args.size}², N = 5, {args.layers} layers, {args.workers} workers, "
        f"each behind a relay on its own host, {args.rounds} rounds of {args.latencies} ms "
        f"one way on one cluster; model: the ℓ = 0 run + k · ℓ, k = {K}"
    )
    measured: dict[float, list[float]] = {latency: [] for latency in args.latencies}
    with (
        tempfile.TemporaryDirectory() as root,
        netns_cluster(Path(root), args.workers, 3000, worker_latency=0.0) as c,
    ):
        for round_ in range(args.rounds):
            for latency_ms in args.latencies:
                for link in c.links.values():
                    link.delay = latency_ms / 1000
                    link.late.clear()
                seconds, iterations = per_iteration(c, run(c, config))
                measured[latency_ms].append(seconds)
                late = [x for link in c.links.values() for x in link.late]
                print(
                    f"  round {round_ + 1}, ℓ = {latency_ms:g} ms: {seconds * 1000:.1f} ms per "
                    f"iteration (median of {args.layers - 1} layers, {iterations:g} iterations); "
                    f"the relays wrote chunks {statistics.median(late) * 1000:.2f} ms (median), "
                    f"{statistics.mean(late) * 1000:.2f} ms (mean) after they were due"
                )
    medians = {latency: statistics.median(runs) for latency, runs in measured.items()}
    base = medians.get(0.0)
    if base is None:
        return
    delayed = sorted(latency for latency in medians if latency > 0)
    fitted = refit(medians, delayed[:-1]) if len(delayed) >= 3 else None
    print(
        f"| ℓ (one way) | k · ℓ model (k = {K}) | error | measured | refitted model | error |"
        "\n|---|---|---|---|---|---|"
    )
    for latency_ms, seconds in medians.items():
        model = base + K * latency_ms / 1000
        line = (
            f"| {latency_ms:g} ms | {model * 1000:.1f} ms | {(seconds - model) / model:+.0%} | "
            f"{seconds * 1000:.1f} ms |"
        )
        if fitted is not None and latency_ms > 0:
            a, k = fitted
            again = base + a + k * latency_ms / 1000
            line += f" {again * 1000:.1f} ms | {(seconds - again) / again:+.0%} |"
        print(line)
    if fitted is not None:
        print(
            f"refitted on ℓ = {', '.join(f'{x:g}' for x in delayed[:-1])} ms only: "
            f"T(ℓ) = T(0) + a + k · ℓ with a = {fitted[0] * 1000:.1f} ms, k = {fitted[1]:.1f}; "
            f"ℓ = {delayed[-1]:g} ms is its prediction"
        )


def refit(medians: dict[float, float], latencies: list[float]) -> tuple[float, float]:
    """(a, k) of T(ℓ) − T(0) = a + k · ℓ, least squares over ``latencies`` (ms)."""
    x = [latency / 1000 for latency in latencies]
    y = [medians[latency] - medians[0.0] for latency in latencies]
    k, a = statistics.linear_regression(x, y)
    return a, k


def cuts(args: argparse.Namespace) -> None:
    lease = args.lease_ms / 1000
    print(f"cuts: a worker's switch port down mid-job, lease {lease:g} s, {args.cuts} cuts")
    noticed, reassigned = [], []
    with (
        tempfile.TemporaryDirectory() as root,
        netns_cluster(Path(root), 2, args.lease_ms) as c,
    ):
        job_id = ""
        for number in range(args.cuts):
            if not job_id or state(c, job_id) != "running":
                job_id = c.client.call("submit", config=cut_job(300))[0]["job_id"]
            wait_until(
                lambda: all(c.live_workers().get(w) for w in c.workers),
                "every worker to hold regions",
                120,
            )
            cut_at = time.time()
            c.hosts.cut("worker-1", "link")
            try:
                seen = wait_until(
                    lambda at=cut_at: c.reassigned_without("worker-1", at), "the reassignment", 60
                )
            finally:
                c.hosts.heal("worker-1")
            noticed.append(seen[0])
            reassigned.append(seen[1])
            print(
                f"  cut {number + 1}: noticed after {seen[0]:.2f} s, "
                f"regions reassigned after {seen[1]:.2f} s"
            )
            wait_until(lambda: "worker-1" in c.live_workers(), "worker-1 to rejoin", 60)
    print(
        f"median: noticed after {statistics.median(noticed):.2f} s, reassigned after "
        f"{statistics.median(reassigned):.2f} s (max {max(reassigned):.2f} s) against "
        f"2 × lease = {2 * lease:g} s"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--latencies",
        type=float,
        nargs="*",
        default=[0.0, 1.0, 5.0],
        help="one-way latencies of the workers' links (ms); 0 is the relay alone; none: skip",
    )
    parser.add_argument("--rounds", type=int, default=3, help="rounds over the latencies")
    parser.add_argument("--size", type=int, default=60, help="grid nodes per side")
    parser.add_argument("--layers", type=int, default=6, help="layers of the latency job")
    parser.add_argument("--workers", type=int, default=2, help="workers, each on its own host")
    parser.add_argument("--cuts", type=int, default=5, help="cuts to time (0: none)")
    parser.add_argument("--lease-ms", type=int, default=1000, help="Zenoh lease in the cut runs")
    args = parser.parse_args()
    reason = unavailable()
    if reason:
        parser.exit(1, f"bench_hosts: {reason}\n")
    print(machine_line())
    if args.latencies:
        latencies(args)
    if args.cuts:
        cuts(args)


if __name__ == "__main__":
    main()
