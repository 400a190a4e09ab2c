"""A whole cluster on this machine, on loopback: router, coordinator, plant-sim, workers,
and (secure clusters) the dashboard on https://127.0.0.1.

``inkjet cluster up`` starts them as detached processes and records their ids in
``.inkjet/cluster.json``. It is secure unless told otherwise: certificates are made in
``.inkjet/certs`` (once), the router listens on ``tls/`` only and grants each role what
it needs (:mod:`inkjet.runtime.access`). ``inkjet cluster down`` stops exactly those
processes (after checking each id still runs the service it was started as) with SIGTERM,
so every service closes its Zenoh session on the way out. Logs go to ``.inkjet/logs/<service>.log``.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import time
from collections.abc import Callable
from pathlib import Path

from pydantic import BaseModel

from inkjet.resources import available_cores
from inkjet.runtime.certs import ensure_cluster, users_in
from inkjet.runtime.keys import ADMIN
from inkjet.runtime.processes import SERVICES, alive, free_port, spawn, terminate


class ClusterState(BaseModel):
    """What ``cluster.json`` records."""

    endpoint: str
    namespace: str
    state_dir: str
    processes: dict[str, int]  # name (router, coordinator, plant, worker-1 …) → pid
    certs: str | None = None  # the certificates' directory, if the cluster is secure
    dashboard: str | None = None  # the dashboard's address, if one was started
    users: list[str] = []  # the users whose certificates the router admits (found at start)

    @property
    def port(self) -> int:
        return int(self.endpoint.rsplit(":", 1)[1])

    @property
    def dashboard_port(self) -> int | None:
        return int(self.dashboard.rstrip("/").rsplit(":", 1)[1]) if self.dashboard else None


def state_file(root: Path) -> Path:
    return root / "cluster.json"


def _ports_file(root: Path) -> Path:
    """The last cluster's router and dashboard ports, kept after ``down`` for the next ``up``."""
    return root / "ports.json"


def _last_ports(root: Path) -> dict[str, int]:
    try:
        return {k: int(v) for k, v in json.loads(_ports_file(root).read_text()).items()}
    except (OSError, ValueError, AttributeError):
        return {}


def _reuse(last: int | None) -> int:
    """The port ``last`` if it is free again, else a free one."""
    return last if last and port_free(last) else free_port()


def read_state(root: Path) -> ClusterState | None:
    path = state_file(root)
    return ClusterState.model_validate_json(path.read_text()) if path.is_file() else None


def running(state: ClusterState) -> dict[str, int]:
    """The recorded processes that still run their service."""
    return {name: pid for name, pid in state.processes.items() if _is_service(pid, name)}


def _service(name: str) -> str:
    return "worker" if name.startswith("worker-") else name


def _is_service(pid: int, name: str) -> bool:
    """True if ``pid`` is alive and (where /proc tells) still runs service ``name``."""
    if not alive(pid):
        return False
    cmdline = Path(f"/proc/{pid}/cmdline")
    if not cmdline.exists():
        return True
    try:
        return SERVICES[_service(name)] in cmdline.read_bytes().decode(errors="replace")
    except OSError:
        return False


def up(
    root: Path,
    workers: int,
    port: int | None,
    namespace: str,
    lease_ms: int,
    worker_mode: str = "client",
    secure: bool = True,
    dashboard_port: int | None = None,
) -> ClusterState:
    """Start router, coordinator, plant-sim and ``workers`` workers on 127.0.0.1.

    ``worker_mode`` "peer" lets the workers exchange halos directly (the router still
    introduces them); the other services stay clients of the router. ``secure`` (mutual
    TLS and access control) makes the certificates in ``root/certs`` if they are missing.
    ``dashboard_port`` (0: a free one) also starts the dashboard on https://127.0.0.1;
    it needs a secure cluster, since it admits browsers by their client certificates.
    Ports not given keep the last cluster's in ``root`` while they are free, so a restart
    leaves the addresses a user has (a browser's bookmark, an endpoint) as they were.
    """
    existing, last = read_state(root), _last_ports(root)
    if dashboard_port is not None and not secure:
        raise RuntimeError(
            "the dashboard needs a secure cluster (it admits browsers by the cluster's client "
            "certificates): leave out --insecure, or start without the dashboard"
        )
    if dashboard_port == 0:
        dashboard_port = _reuse(last.get("dashboard"))
    if dashboard_port is not None and not port_free(dashboard_port):
        raise RuntimeError(
            f"port {dashboard_port} on 127.0.0.1 is in use; pick another with --dashboard-port"
        )
    if existing is not None and running(existing):
        raise RuntimeError(
            f"a cluster is already up at {existing.endpoint} (processes "
            f"{sorted(running(existing))}); run `inkjet cluster down` first"
        )
    port = port or _reuse(last.get("router"))
    if not port_free(port):
        raise RuntimeError(f"port {port} on 127.0.0.1 is in use; pick another with --port")
    endpoint = f"{'tls' if secure else 'tcp'}/127.0.0.1:{port}"
    state_dir = root / "coordinator"
    env = {
        "INKJET_CONNECT": endpoint,
        "INKJET_NAMESPACE": namespace,
        "INKJET_LEASE_MS": str(lease_ms),
        "INKJET_ROUTER_LISTEN": endpoint,
        "INKJET_ROUTER_LEASE_MS": str(lease_ms),
        "INKJET_ROUTER_NAMESPACE": namespace,
        "INKJET_STATE_DIR": str(state_dir),
    }
    certs = (root / "certs").resolve() if secure else None
    users: list[str] = []
    if certs is not None:
        ensure_cluster(certs)
        users = users_in(certs)
        env |= {
            "INKJET_CERTS": str(certs),
            "INKJET_ROUTER_CERTS": str(certs),
            "INKJET_ROUTER_USERS": ",".join(users),
        }
    logs = root / "logs"
    worker_names = [f"worker-{i + 1}" for i in range(workers)]
    names = ["router", "coordinator", "plant", *worker_names]
    threads = str(max(1, available_cores() // max(1, workers)))  # the cores, shared out
    own = {
        n: {"INKJET_WORKER_ID": n, "INKJET_MODE": worker_mode, "INKJET_THREADS": threads}
        for n in worker_names
    }
    if dashboard_port is not None:
        names.append("dashboard")
        own["dashboard"] = {
            "INKJET_HTTP_HOST": "127.0.0.1",
            "INKJET_HTTP_PORT": str(dashboard_port),
        }
    processes = {}
    for name in names:
        extra = own.get(name, {})
        processes[name] = spawn(
            _service(name), {**env, **extra}, logs / f"{name}.log", detach=True
        ).pid  # the others retry until the router is up
    state = ClusterState(
        endpoint=endpoint,
        namespace=namespace,
        state_dir=str(state_dir),
        processes=processes,
        certs=str(certs) if certs else None,
        dashboard=f"https://127.0.0.1:{dashboard_port}/" if dashboard_port else None,
        users=sorted({*users, ADMIN}) if users else [],  # the router always admits the admin
    )
    root.mkdir(parents=True, exist_ok=True)
    state_file(root).write_text(state.model_dump_json(indent=2))
    ports = {"router": port} | ({"dashboard": dashboard_port} if dashboard_port else {})
    _ports_file(root).write_text(json.dumps(ports))
    return state


def port_free(port: int) -> bool:
    """Nothing listens on 127.0.0.1:``port`` (connections of a stopped cluster still closing,
    in TIME_WAIT, do not count: the services bind with SO_REUSEADDR)."""
    with socket.socket() as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            probe.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def wait_listening(port: int, limit: float) -> bool:
    """True once something accepts TCP connections on 127.0.0.1:``port`` (our router)."""
    deadline = time.monotonic() + limit
    while time.monotonic() < deadline:
        with socket.socket() as probe:
            if probe.connect_ex(("127.0.0.1", port)) == 0:
                return True
        time.sleep(0.1)
    return False


def down(
    root: Path, grace: float = 20.0, waiting: Callable[[list[str]], None] | None = None
) -> list[str]:
    """Stop the recorded processes (workers first, router last); the names stopped.

    ``waiting`` hears, now and then, the names of those still closing their sessions.
    """
    state = read_state(root)
    if state is None:
        return []
    order = sorted(running(state).items(), key=lambda item: _stop_rank(item[0]))
    services = {pid: name for name, pid in order if name != "router"}
    for pid in services:
        terminate(pid)
    _wait_gone(services, grace, waiting)
    for name, pid in order:
        if name == "router":
            terminate(pid)
            _wait_gone({pid: name}, grace, waiting)
    for name, pid in order:
        if _is_service(pid, name):
            os.kill(pid, signal.SIGKILL)
    state_file(root).unlink(missing_ok=True)
    return [name for name, _ in order]


def _stop_rank(name: str) -> int:
    return {"dashboard": 0, "coordinator": 1, "plant": 2, "router": 3}.get(name, 0)


def _wait_gone(
    names: dict[int, str], grace: float, waiting: Callable[[list[str]], None] | None
) -> None:
    """Until the processes ``names`` (pid → name) are gone or ``grace`` s have passed."""
    pids = list(names)
    deadline = time.monotonic() + grace
    while (left := [names[pid] for pid in pids if alive(pid)]) and time.monotonic() < deadline:
        if waiting:
            waiting(left)
        _reap(pids)
        time.sleep(0.1)
    _reap(pids)


def _reap(pids: list[int]) -> None:
    """Collect exited children of this process (detached ones are not, which is fine)."""
    for pid in pids:
        with contextlib.suppress(ChildProcessError):
            os.waitpid(pid, os.WNOHANG)
