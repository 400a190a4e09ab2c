"""What security costs: per-iteration time of DMPC on 2 workers over plain TCP and over
mutual TLS with access control, each with and without Zenoh's shared memory, side by side.

The configurations take turns, round after round, on the same jobs, so the machine's
noise falls on all of them alike; medians per configuration and their ratio to plain TCP
with shared memory are printed. First, how long a legitimate client takes to get in during
a stream of bad TLS handshakes: TCP connections sending garbage, at a few rates, and Zenoh
sessions trying plain TCP on the TLS port back to back (the flood of
``tests/test_security.py``). Then two jobs: a 12 × 12 grid, where an iteration is nearly
all messaging, and a 100 × 100 grid, N = 5, where the exports are tens of kB::

    uv run python benchmarks/bench_security.py                # 3 rounds
    uv run python benchmarks/bench_security.py --rounds 5
    uv run python benchmarks/bench_security.py --rounds 0     # the bad handshakes only
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import socket
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import zenoh
from bench_runtime import Bench, job
from inkjet.runtime.certs import create_cluster
from inkjet.runtime.processes import free_port
from inkjet.runtime.session import close, open_session, zenoh_config
from inkjet_coordinator.service import CoordinatorSettings
from inkjet_router.service import RouterSettings, open_router

CONFIGURATIONS = {
    "tcp, shared memory": {"certs": False, "shared_memory": True},
    "TLS + ACL, shared memory": {"certs": True, "shared_memory": True},
    "tcp, no shared memory": {"certs": False, "shared_memory": False},
    "TLS + ACL, no shared memory": {"certs": True, "shared_memory": False},
}
JOBS = {
    "12 × 12, N = 2 (messaging)": (job(12, 2, (2, 2), 1e-7), 4),
    "100 × 100, N = 5": (job(100, 5, (4, 4), 1e-4), 3),
}


def per_iteration(bench: Bench, config, layers: int) -> float:
    """Seconds per iteration of the distributed solve, over the layers after the first."""
    rows = bench.run(config, layers)[1:]
    return sum(r[0].seconds for r in rows) / sum(r[0].iterations for r in rows)


def garbage_connection(port: int) -> bool:
    """One TCP connection that sends a few bytes of garbage and closes; False if it could
    not connect."""
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=1.0) as bad:
            bad.sendall(b"\x16\x03\x01\x00\x05hello")
    except OSError:
        return False
    return True


def plain_tcp_session(port: int) -> bool:
    """One Zenoh session that tries plain TCP on the TLS port, and fails its handshake."""
    config = zenoh_config("client", [f"tcp/127.0.0.1:{port}"], [], 2000)
    config.insert_json5("connect/timeout_ms", "300")
    with contextlib.suppress(zenoh.ZError):
        zenoh.open(config).close()
    return True


BadHandshake = Callable[[int], bool]
KINDS: dict[str, BadHandshake] = {
    "garbage": garbage_connection,
    "plain tcp session": plain_tcp_session,
}


def bad_handshakes(
    attempt: BadHandshake, port: int, rate: float, stop: threading.Event, sent: list[int]
) -> None:
    """``attempt`` after ``attempt``, ``rate`` per second (negative: as fast as they go),
    until ``stop``; ``sent`` counts those made."""
    while not stop.is_set():
        if attempt(port):
            sent[0] += 1
        if rate > 0:
            time.sleep(1.0 / rate)


def flood(certs: Path, streams: list[tuple[str, float]], tries: int = 3) -> None:
    """How long a legitimate client takes to get in while bad handshakes arrive, for each
    (kind, rate per second) of ``streams``.

    Zenoh pauses its TLS accept loop after each failed handshake, so a fast enough stream
    queues everyone behind it.
    """
    port = free_port()
    endpoint = f"tls/127.0.0.1:{port}"
    router = open_router(RouterSettings(listen=[endpoint], certs=certs, namespace="bench"))
    client = CoordinatorSettings(
        connect=[endpoint], namespace="bench", certs=certs, open_attempts=2
    )
    logging.getLogger("inkjet.runtime.session").setLevel(logging.ERROR)  # retries are expected
    print("\nlegitimate client's session open while bad TLS handshakes arrive (median of "
          f"{tries})")  # fmt: skip
    try:
        for kind, rate in streams:
            stop, sent = threading.Event(), [0]
            flooder = threading.Thread(
                target=bad_handshakes, args=(KINDS[kind], port, rate, stop, sent), daemon=True
            )
            if rate != 0:
                flooder.start()
            time.sleep(1.0)
            opens = []
            for _ in range(tries):
                began = time.perf_counter()
                try:
                    open_session(client, "bench client").close()
                except ConnectionError:
                    opens.append(float("inf"))  # did not get in within 2 attempts
                    continue
                opens.append(time.perf_counter() - began)
            stop.set()
            if rate != 0:
                flooder.join(timeout=5)
            label = "none" if rate == 0 else ("unthrottled" if rate < 0 else f"{rate:g}/s")
            print(f"  {kind:>17} {label:>12}: open {np.median(opens) * 1e3:8.1f} ms "
                  f"(max {max(opens) * 1e3:.0f} ms), {sent[0]} bad handshakes")  # fmt: skip
    finally:
        close(router, "router")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=3, help="0: the bad handshakes only")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument(
        "--flood-rates",
        type=float,
        nargs="+",
        default=[0, 5, 10, 20, 50],
        help="garbage connections per second for the flood test (0: none, -1: unthrottled)",
    )
    args = parser.parse_args()
    print(f"{os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f} at start")
    certs = Path(tempfile.mkdtemp(prefix="bench-security-"))
    create_cluster(certs)
    # the plain sessions first: a fast garbage stream leaves the router a backlog to work off
    flood(certs, [("plain tcp session", -1)] + [("garbage", rate) for rate in args.flood_rates])
    if not args.rounds:
        return
    times: dict[tuple[str, str], list[float]] = {}
    for round_ in range(args.rounds):
        for name, options in CONFIGURATIONS.items():
            bench = Bench(
                args.workers,
                certs=certs if options["certs"] else None,
                shared_memory=options["shared_memory"],
            )
            try:
                for label, (config, layers) in JOBS.items():
                    seconds = per_iteration(bench, config, layers)
                    times.setdefault((label, name), []).append(seconds)
                    print(f"  round {round_ + 1}  {name:<28} {label:<28} {seconds * 1e3:7.2f} ms")
            finally:
                bench.close()
    print(f"\nmedian per DMPC iteration, {args.workers} workers, {args.rounds} rounds")
    for label in JOBS:
        base = float(np.median(times[(label, "tcp, shared memory")]))
        print(f"  {label}")
        for name in CONFIGURATIONS:
            median = float(np.median(times[(label, name)]))
            print(f"    {name:<28} {median * 1e3:7.2f} ms   × {median / base:.2f}")


if __name__ == "__main__":
    main()
