"""How long a region worker takes to stop on SIGTERM: until it exits, and until the
coordinator's view of the cluster has lost it.

A router and a membership watcher run in this process; each run spawns a worker (client
or peer mode), waits for its liveliness token, sends SIGTERM and times the exit (the worker
closes its Zenoh session first) and the token's going. ``docker stop`` and ``inkjet cluster
down`` wait for the same shutdown. Medians over ``--runs``::

    uv run python benchmarks/bench_shutdown.py
    uv run python benchmarks/bench_shutdown.py --runs 5 --modes client
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

from inkjet.runtime.processes import free_port, spawn
from inkjet.runtime.session import SessionSettings, close, open_session
from inkjet_coordinator.membership import Membership
from inkjet_router.service import RouterSettings, open_router

from common import machine_line

NAMESPACE = "benchshutdown"


def wait_for(condition: Callable[[], bool], limit: float = 60.0) -> float:
    """Poll ``condition()`` every millisecond; the seconds it took (a hang raises)."""
    began = time.perf_counter()
    while not condition():
        if time.perf_counter() - began > limit:
            raise TimeoutError(f"no change within {limit:g} s")
        time.sleep(0.001)
    return time.perf_counter() - began


def stop_once(endpoint: str, membership: Membership, mode: str, log: Path) -> tuple[float, float]:
    """(seconds from SIGTERM to exit, seconds from SIGTERM until the token is gone)."""
    env = {
        "INKJET_CONNECT": endpoint,
        "INKJET_NAMESPACE": NAMESPACE,
        "INKJET_WORKER_ID": "w-stop",
        "INKJET_MODE": mode,
    }
    worker = spawn("worker", env, log)
    try:
        wait_for(lambda: membership.live() == ["w-stop"])
        began = time.perf_counter()
        worker.terminate()
        gone = wait_for(lambda: membership.live() == [])
        code = worker.wait(timeout=60)
        exited = time.perf_counter() - began
    finally:
        if worker.poll() is None:
            worker.kill()
    if code != 0:
        raise RuntimeError(f"the worker exited with {code}; see {log}")
    return exited, gone


def ms(seconds: tuple[float, ...]) -> str:
    """The median and the largest of ``seconds``, in milliseconds."""
    return f"{statistics.median(seconds) * 1e3:6.0f} ms (max {max(seconds) * 1e3:.0f})"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--runs", type=int, default=3, help="stops per mode (median)")
    parser.add_argument("--modes", nargs="+", default=["client", "peer"])
    args = parser.parse_args()
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = open_router(RouterSettings(listen=[endpoint]))
    settings = SessionSettings(connect=[endpoint], namespace=NAMESPACE)
    session = open_session(settings, "bench watcher")
    membership = Membership(session, settings.keys)
    logs = Path(tempfile.mkdtemp(prefix="bench-shutdown-"))
    print(f"worker stop on SIGTERM, median of {args.runs}, {machine_line()}")
    try:
        for mode in args.modes:
            log = logs / f"{mode}.log"
            exits, gones = zip(
                *(stop_once(endpoint, membership, mode, log) for _ in range(args.runs)),
                strict=True,
            )
            print(f"  {mode:>6} mode: exit {ms(exits)}, token gone {ms(gones)}")
    finally:
        membership.close()
        close(session, "bench watcher")
        close(router, "router")


if __name__ == "__main__":
    main()
