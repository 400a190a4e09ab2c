"""Hosts as network namespaces: a cluster whose links can really be cut.

Each host is a network namespace with one interface, ``eth0``, an address in
``10.77.0.0/24`` and a veth pair to a bridge in a namespace of its own (the switch), so
nothing of a run is in this machine's own namespace: no interface, no route, no iptables
rule (bridged traffic meets the switch's empty tables, not the host's). Namespaces are
named ``ijnet-<pid>-<run>-<host>``, so parallel runs never collide, and a run first removes
the namespaces of runs whose process is gone. Closing removes every namespace — and with them
their veths, bridge and iptables rules — after killing what still runs inside.

A link is cut by taking its switch port down (both ways), or by iptables DROP rules in the
host's namespace on ``eth0``, incoming, outgoing or both; :meth:`Hosts.heal` undoes either.
The services are the real ones, started with ``ip netns exec`` over mutual TLS with
certificates from ``inkjet cluster certs --host`` for the router's address. This process
reaches the router through a relay (:class:`delay_relay.DelayRelay`) that listens on
127.0.0.1 here and connects out from a client host. Needs root and ``ip``.
"""

from __future__ import annotations

import ast
import contextlib
import os
import re
import shutil
import signal
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Literal

from helpers import wait_until
from inkjet.runtime.client import Client
from inkjet.runtime.processes import alive, spawn
from inkjet.runtime.session import SessionSettings, close, open_session

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from delay_relay import DelayRelay

PREFIX = "ijnet"
SUBNET = "10.77.0"
ROUTER_PORT = 7447
LOG_LINE = re.compile(r"^(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3}) \w+ [\w.]+: (.*)$", re.M)
Cut = Literal["link", "drop-both", "drop-in", "drop-out"]
CUTS: tuple[Cut, ...] = ("link", "drop-both", "drop-in", "drop-out")


def unavailable() -> str | None:
    """Why hosts cannot be made here, or None if they can."""
    if os.geteuid() != 0:
        return "network namespaces need root"
    for tool in ("ip", "iptables"):
        if shutil.which(tool) is None:
            return f"`{tool}` is not installed"
    probe = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True)
    if probe.returncode != 0:
        return f"`ip netns` is unavailable: {probe.stderr.strip()}"
    return None


def sh(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    """Run one command; a failure names the command and its error output."""
    result = subprocess.run(args, capture_output=True, text=True, stdin=subprocess.DEVNULL)
    if check and result.returncode != 0:
        raise RuntimeError(f"{' '.join(args)} exited {result.returncode}: {result.stderr.strip()}")
    return result


def namespaces() -> list[str]:
    return [line.split()[0] for line in sh("ip", "netns", "list").stdout.splitlines() if line]


def remove_namespace(name: str) -> None:
    """Kill what runs in ``name`` (SIGTERM, then SIGKILL after 5 s), then delete it."""
    pids = [int(p) for p in sh("ip", "netns", "pids", name, check=False).stdout.split()]
    for sig in (signal.SIGTERM, signal.SIGKILL):
        for pid in pids:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, sig)
        deadline = time.monotonic() + 5
        while any(alive(pid) for pid in pids) and time.monotonic() < deadline:
            for pid in pids:
                with contextlib.suppress(ChildProcessError):
                    os.waitpid(pid, os.WNOHANG)
            time.sleep(0.05)
    sh("ip", "netns", "del", name, check=False)


def remove_leftovers() -> list[str]:
    """Remove the namespaces of earlier runs whose process is no longer alive."""
    gone = []
    for name in namespaces():
        match = re.fullmatch(rf"{PREFIX}-(\d+)-\w+-.+", name)
        if match and not alive(int(match.group(1))):
            remove_namespace(name)
            gone.append(name)
    return gone


@dataclass
class Host:
    """One emulated host: its namespace, address and switch port."""

    name: str
    netns: str
    address: str
    port: str  # the veth end on the switch
    cut: Cut | None = None


class Hosts:
    """The hosts and the switch of one run; a context manager that removes them all."""

    def __init__(self) -> None:
        self.run = f"{PREFIX}-{os.getpid()}-{uuid.uuid4().hex[:6]}"
        self.switch = f"{self.run}-switch"
        self.hosts: dict[str, Host] = {}

    def __enter__(self) -> Hosts:
        remove_leftovers()
        sh("ip", "netns", "add", self.switch)
        sh("ip", "-n", self.switch, "link", "add", "br0", "type", "bridge")
        sh("ip", "-n", self.switch, "link", "set", "br0", "up")
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Remove every namespace of this run (hosts first, then the switch)."""
        mine = [n for n in namespaces() if n.startswith(f"{self.run}-")]
        for name in sorted(mine, key=lambda n: n == self.switch):
            remove_namespace(name)

    def add(self, name: str) -> Host:
        """A new host ``name`` (letters, digits, dashes) on the switch, at the next address."""
        if len(self.hosts) >= 250:
            raise ValueError("at most 250 hosts fit in the subnet")
        netns, port = f"{self.run}-{name}", f"p{len(self.hosts)}"
        address = f"{SUBNET}.{len(self.hosts) + 1}"
        sh("ip", "netns", "add", netns)
        sh(
            "ip",
            "-n",
            self.switch,
            "link",
            "add",
            port,
            "type",
            "veth",
            "peer",
            "eth0",
            "netns",
            netns,
        )
        sh("ip", "-n", self.switch, "link", "set", port, "master", "br0", "up")
        sh("ip", "-n", netns, "addr", "add", f"{address}/24", "dev", "eth0")
        for device in ("lo", "eth0"):
            sh("ip", "-n", netns, "link", "set", device, "up")
        host = self.hosts[name] = Host(name, netns, address, port)
        return host

    def cut(self, name: str, how: Cut) -> None:
        """Cut ``name``'s link: its switch port down, or DROP on eth0 (in, out or both)."""
        host = self.hosts[name]
        if host.cut is not None:
            raise RuntimeError(f"host {name} is already cut ({host.cut})")
        if how == "link":
            sh("ip", "-n", self.switch, "link", "set", host.port, "down")
        else:
            for rule in _drop_rules(how):
                sh("ip", "netns", "exec", host.netns, "iptables", "-I", *rule)
        host.cut = how

    def heal(self, name: str) -> None:
        """Undo :meth:`cut`: the port up again, or the DROP rules deleted."""
        host = self.hosts[name]
        if host.cut == "link":
            sh("ip", "-n", self.switch, "link", "set", host.port, "up")
        elif host.cut is not None:
            for rule in _drop_rules(host.cut):
                sh("ip", "netns", "exec", host.netns, "iptables", "-D", *rule)
        host.cut = None

    def rules(self, name: str) -> str:
        """The host's iptables rules, as ``iptables -S`` prints them."""
        return sh("ip", "netns", "exec", self.hosts[name].netns, "iptables", "-S").stdout


def _drop_rules(how: Cut) -> list[tuple[str, ...]]:
    rules = {
        "in": ("INPUT", "-i", "eth0", "-j", "DROP"),
        "out": ("OUTPUT", "-o", "eth0", "-j", "DROP"),
    }
    return [rules[d] for d in ("in", "out") if how in ("drop-both", f"drop-{d}")]


@dataclass
class NetnsCluster:
    """Router, coordinator, plant-sim and workers, each on its own host, and a client here."""

    hosts: Hosts
    root: Path
    env: dict[str, str]
    settings: SessionSettings  # how this process reaches the router
    client: Client
    workers: list[str]
    processes: dict[str, subprocess.Popen] = field(default_factory=dict)
    links: dict[str, DelayRelay] = field(default_factory=dict)  # a worker's delaying relay

    def log(self, name: str) -> str:
        path = self.root / "logs" / f"{name}.log"
        return path.read_text(errors="replace") if path.exists() else ""

    def start(self, name: str, service: str, extra: dict[str, str] | None = None) -> None:
        self.processes[name] = spawn(
            service,
            {**self.env, **(extra or {})},
            self.root / "logs" / f"{name}.log",
            netns=self.hosts.hosts[name].netns,
        )

    def live_workers(self) -> dict[str, list[int]]:
        """The coordinator's view: each live worker and the regions it holds."""
        return self.client.call("workers")[0]["workers"]

    def lines_since(self, name: str, since: float) -> list[tuple[float, str]]:
        """(time, message) of the log lines ``name`` wrote at or after ``since`` (epoch s)."""
        found = []
        for stamp, text in LOG_LINE.findall(self.log(name)):
            at = datetime.strptime(stamp, "%Y-%m-%d %H:%M:%S,%f").timestamp()
            if at >= since - 0.001:  # the log's stamps are to the millisecond
                found.append((at, text))
        return found

    def reassigned_without(self, worker: str, since: float) -> tuple[float, float] | None:
        """(seconds to notice, seconds to reassign), both from ``since``, once the
        coordinator has logged ``worker`` gone and then an assignment without it."""
        lines = self.lines_since("coordinator", since)
        gone = first(lines, rf"worker {worker} is gone")
        if gone is None:
            return None
        later = [(at, text) for at, text in lines if at >= gone[0]]
        epoch = first(later, r"epoch \d+: regions (\{.*\})$")
        if epoch is None or worker in ast.literal_eval(epoch[1].group(1)):
            return None
        return gone[0] - since, epoch[0] - since


def first(lines: list[tuple[float, str]], pattern: str) -> tuple[float, re.Match] | None:
    """The first of ``lines`` matching ``pattern``: its time and the match."""
    for at, text in lines:
        match = re.search(pattern, text)
        if match:
            return at, match
    return None


@contextlib.contextmanager
def netns_cluster(
    root: Path,
    workers: int,
    lease_ms: int,
    namespace: str = "netns",
    worker_latency: float | None = None,
) -> Iterator[NetnsCluster]:
    """A secure cluster on hosts ``router``, ``coordinator``, ``plant``, ``worker-1`` …,
    handed over once the coordinator answers and every worker has joined.

    ``worker_latency`` (s, one way): each worker reaches the router through a relay on its
    own host that delays its link by that much (0 for the relay alone); the relays are
    ``links``, whose ``delay`` may be changed between jobs.
    """
    with Hosts() as hosts:
        router = hosts.add("router")
        for name in ("coordinator", "plant", *(f"worker-{i + 1}" for i in range(workers))):
            hosts.add(name)
        client_host = hosts.add("client")
        certs = root / "certs"
        inkjet = str(Path(sys.executable).with_name("inkjet"))
        sh(inkjet, "cluster", "certs", str(certs), "--host", router.address)
        endpoint = f"tls/{router.address}:{ROUTER_PORT}"
        env = {
            "INKJET_CONNECT": endpoint,
            "INKJET_NAMESPACE": namespace,
            "INKJET_LEASE_MS": str(lease_ms),
            "INKJET_CERTS": str(certs),
            "INKJET_SHARED_MEMORY": "false",  # hosts share no /dev/shm
            "INKJET_ROUTER_LISTEN": endpoint,
            "INKJET_ROUTER_LEASE_MS": str(lease_ms),
            "INKJET_ROUTER_NAMESPACE": namespace,
            "INKJET_ROUTER_CERTS": str(certs),
            "INKJET_ROUTER_USERS": "client",
            "INKJET_ROUTER_SHARED_MEMORY": "false",
            "INKJET_STATE_DIR": str(root / "coordinator"),
        }
        relay = DelayRelay(ROUTER_PORT, 0.0, router.address, target_netns=client_host.netns)
        settings = SessionSettings(
            connect=[f"tls/127.0.0.1:{relay.port}"],
            namespace=namespace,
            certs=certs,
            shared_memory=False,
        )
        session = None
        started = NetnsCluster(hosts, root, env, settings, None, [])  # type: ignore[arg-type]
        relay.start()
        try:
            started.start("router", "router")
            started.start("coordinator", "coordinator")
            started.start("plant", "plant")
            for i in range(workers):
                name = f"worker-{i + 1}"
                own = {"INKJET_WORKER_ID": name}
                if worker_latency is not None:
                    netns = hosts.hosts[name].netns
                    link = DelayRelay(
                        ROUTER_PORT, worker_latency, router.address, "127.0.0.1", netns, netns
                    )
                    link.start()
                    started.links[name] = link
                    own["INKJET_CONNECT"] = f"tls/127.0.0.1:{link.port}"
                started.start(name, "worker", own)
                started.workers.append(name)
            session = open_session(settings, "test client")
            started.client = Client(session, settings.keys, timeout=60)
            wait_until(started.client.coordinator_alive, "the coordinator")
            wait_until(lambda: len(started.live_workers()) == workers, f"{workers} workers")
            yield started
        finally:
            if session is not None:
                close(session, "test client")
            for each in [relay, *started.links.values()]:
                each.stop()
            for process in started.processes.values():
                process.terminate()
            for process in started.processes.values():
                with contextlib.suppress(subprocess.TimeoutExpired):
                    process.wait(timeout=10)
