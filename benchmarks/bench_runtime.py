"""Distributed runtime benchmark on loopback: messaging cost per DMPC iteration, and the
per-layer solve time of a 200 × 200, N = 5 job on 2 workers next to the in-process DMPC.

The coordinator's solver and a router run in this process; the workers are spawned
processes. Both sides solve the same scans, so their iteration counts are equal and the
times compare like for like::

    uv run python benchmarks/bench_runtime.py                        # 2 workers, 200², 4 × 4
    uv run python benchmarks/bench_runtime.py --codec                # encode, decode: µs a message
    uv run python benchmarks/bench_runtime.py --workers 4 --size 100 --regions 2
    INKJET_MODE=peer uv run python benchmarks/bench_runtime.py       # workers as Zenoh peers
"""

from __future__ import annotations

import argparse
import os
import queue
import tempfile
import time
from pathlib import Path

import numpy as np
from delay_relay import DelayRelay
from inkjet.config import JobConfig
from inkjet.mpc.dmpc import DistributedMPC
from inkjet.mpc.job_model import ControlModel, build_control_model
from inkjet.runtime.processes import free_port, spawn
from inkjet.runtime.session import close, open_session
from inkjet_coordinator.membership import Membership
from inkjet_coordinator.service import CoordinatorSettings
from inkjet_coordinator.solver import DistributedSolver, Event
from inkjet_router.service import RouterSettings, open_router


def job(size: int, horizon: int, regions: tuple[int, int], tolerance: float) -> JobConfig:
    return JobConfig.model_validate(
        {
            "name": f"bench{size}",
            "grid": {"nx": size, "ny": size},
            "part": {"layers": 10},
            "controller": {
                "regions": list(regions),
                "horizon": horizon,
                "tolerance": tolerance,
                "max_iterations": 2000,
            },
        }
    )


def scans(model: ControlModel, count: int) -> list[np.ndarray]:
    """Noisy 'scans' around the reference, the same for both solvers."""
    rng = np.random.default_rng(0)
    return [model.reference(i) + rng.normal(0, 0.003, model.grid.n) for i in range(count)]


class Bench:
    """A router and this process's coordinator side, with ``workers`` spawned workers.

    ``certs``: the cluster's certificates, for mutual TLS and access control on every link
    (:mod:`inkjet.runtime.certs`); ``shared_memory`` as the services' setting.
    """

    def __init__(
        self,
        workers: int,
        latency_ms: float = 0.0,
        certs: Path | None = None,
        shared_memory: bool = True,
    ) -> None:
        port = free_port()
        endpoint = f"{'tls' if certs else 'tcp'}/127.0.0.1:{port}"
        self.router = open_router(
            RouterSettings(
                listen=[endpoint], certs=certs, namespace="bench", shared_memory=shared_memory
            )
        )
        self.relay = None
        worker_endpoint = endpoint
        if latency_ms > 0:  # the workers' link to the router, as if they were on other hosts
            self.relay = DelayRelay(port, latency_ms / 1000)
            self.relay.start()
            worker_endpoint = endpoint.replace(str(port), str(self.relay.port))
        self.settings = CoordinatorSettings(  # a client whatever INKJET_MODE says (workers')
            connect=[endpoint],
            namespace="bench",
            certs=certs,
            shared_memory=shared_memory,
            mode="client",
            zenoh_config=None,
        )
        self.session = open_session(self.settings, "bench")
        self.events: queue.Queue[Event] = queue.Queue()
        self.membership = Membership(self.session, self.settings.keys, self.events.put)
        logs = Path(tempfile.mkdtemp(prefix="bench-runtime-"))
        env = {
            "INKJET_CONNECT": worker_endpoint,
            "INKJET_NAMESPACE": "bench",
            "INKJET_LOG_LEVEL": "WARNING",
            "INKJET_MODE": os.environ.get("INKJET_MODE", "client"),
        }
        if certs is not None:
            env["INKJET_CERTS"] = str(certs)
        env["INKJET_SHARED_MEMORY"] = str(shared_memory).lower()
        self.procs = [
            spawn("worker", {**env, "INKJET_WORKER_ID": f"b{i}"}, logs / f"b{i}.log")
            for i in range(workers)
        ]
        while len(self.membership.live()) < workers:
            time.sleep(0.1)
        self.jobs = 0
        self.worst = 0.0  # largest |Δu| (pL) between the two sides so far

    def close(self) -> None:
        for proc in self.procs:
            proc.terminate()
        for proc in self.procs:
            proc.wait()
        self.membership.close()
        close(self.session, "bench")
        close(self.router, "router")
        if self.relay is not None:
            self.relay.stop()

    def run(self, config: JobConfig, count: int) -> list[tuple]:
        """(distributed, in-process) results per layer; the first layer also warms up."""
        model = build_control_model(config)
        self.jobs += 1
        solver = DistributedSolver(
            self.session,
            self.settings.keys,
            f"bench{self.jobs}",
            config.model_dump(mode="json"),
            model,
            self.membership.live,
            self.events,
            lambda: False,
        )
        reference = DistributedMPC.from_model(model)
        results = []
        try:
            for layer, scan in enumerate(scans(model, count)):
                ours = solver.solve(scan, layer)
                theirs = reference.solve(model.layer_inputs(scan, layer))
                assert ours.iterations == theirs.iterations
                self.worst = max(self.worst, float(np.abs(ours.u - theirs.u).max()))
                results.append((ours, theirs))
        finally:
            solver.close()
        return results


def overhead(bench: Bench, workers: int) -> None:
    """A grid so small the arithmetic is negligible: what is left is messaging."""
    config = job(12, 2, (2, 2), 1e-7)
    rows = bench.run(config, 4)[1:]
    ours = sum(r[0].seconds for r in rows) / sum(r[0].iterations for r in rows)
    theirs = sum(r[1].seconds for r in rows) / sum(r[1].iterations for r in rows)
    print(
        f"\nmessaging overhead per DMPC iteration ({workers} workers, 2 × 2 regions, 12 × 12 "
        f"grid, N = 2, {sum(r[0].iterations for r in rows)} iterations)"
    )
    print(f"  distributed, per iteration     {ours * 1e3:8.3f} ms")
    print(f"  in-process arithmetic          {theirs * 1e3:8.3f} ms")
    print(f"  overhead (difference)          {(ours - theirs) * 1e3:8.3f} ms")
    print(
        "  per iteration and share: the gradient exports of its regions that another share "
        "reads, beside one sums message; one step from the coordinator"
    )


def codec() -> None:
    """Encoding and decoding one message of the 12² job's iteration, with no transport."""
    from inkjet.runtime.messages import Kind, StepBody
    from inkjet.runtime.wire import Message, decode, encode

    ids = {"job": "bench1", "layer": 2, "attempt": 1, "iteration": 5, "sender": "b0"}
    messages = {
        "gradient (24 × 2)": Message(
            Kind.GRADIENT, **ids, region=0, arrays={"values": np.ones((24, 2))}
        ),
        "step": Message(Kind.STEP, **ids, body=StepBody(gamma=0.1, stop=False)),
    }
    print("\nper message, median of 7 rounds of 2,000 (µs): build + encode, decode")
    for name, message in messages.items():

        def build_and_encode(message: Message = message) -> bytes:
            return encode(Message(message.kind, **message.ids(), body=message.body,
                                  arrays=message.arrays))  # fmt: skip

        frame = encode(message)
        rounds = {"encode": build_and_encode, "decode": lambda frame=frame: decode(frame)}
        figures = []
        for work in rounds.values():
            times = []
            for _ in range(7):
                began = time.perf_counter()
                for _ in range(2000):
                    work()
                times.append((time.perf_counter() - began) / 2000)
            figures.append(f"{np.median(times) * 1e6:6.1f}")
        print(f"  {name:<20} {'  '.join(figures)}")


def large(bench: Bench, size: int, horizon: int, regions: int, count: int, workers: int) -> None:
    start = time.perf_counter()
    config = job(size, horizon, (regions, regions), 1e-4)
    rows = bench.run(config, count)
    print(
        f"\n{size} × {size}, N = {horizon}, {regions} × {regions} regions on {workers} workers "
        f"vs in-process DMPC (one share of the whole grid; set-up and {count} layers took "
        f"{time.perf_counter() - start:.0f} s)"
    )
    print(
        f"  {'layer':>5} {'iterations':>10} {'distributed s':>14} {'in-process s':>13} {'ratio':>6}"
    )
    for layer, (ours, theirs) in enumerate(rows):
        print(
            f"  {layer:>5} {ours.iterations:>10} {ours.seconds:>14.3f} {theirs.seconds:>13.3f} "
            f"{ours.seconds / theirs.seconds:>6.2f}"
        )
    ours = float(np.median([r[0].seconds for r in rows]))
    theirs = float(np.median([r[1].seconds for r in rows]))
    print(f"  {'median':>5} {'':>10} {ours:>14.3f} {theirs:>13.3f} {ours / theirs:>6.2f}")
    print(f"  largest |Δu| between the two sides: {bench.worst:.1e} pL")
    per_iteration = [r[0].seconds / r[0].iterations for r in rows]
    print(f"  distributed, median per iteration: {np.median(per_iteration) * 1e3:.1f} ms")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--size", type=int, default=200)
    parser.add_argument("--regions", type=int, default=4, help="regions along x and y")
    parser.add_argument("--horizon", type=int, default=5)
    parser.add_argument("--layers", type=int, default=4)
    parser.add_argument(
        "--latency-ms",
        type=float,
        default=0.0,
        help="delay added each way on the workers' link to the router (a TCP relay)",
    )
    parser.add_argument(
        "--codec", action="store_true", help="only time encoding and decoding one message"
    )
    args = parser.parse_args()
    print(f"{os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f} at start")
    if args.codec:
        codec()
        return
    bench = Bench(args.workers, args.latency_ms)
    if args.latency_ms:
        print(f"workers reach the router through a relay adding {args.latency_ms:g} ms each way")
    try:
        overhead(bench, args.workers)
        large(bench, args.size, args.horizon, args.regions, args.layers, args.workers)
    finally:
        bench.close()


if __name__ == "__main__":
    main()
