"""Starting service processes on this machine: for ``inkjet cluster up`` and the tests.

Every service is started as a fresh interpreter (``python -m <module>``), never forked from
a process with an open Zenoh session, and gets its settings through INKJET_* variables.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

SERVICES = {
    "router": "inkjet_router.main",
    "coordinator": "inkjet_coordinator.main",
    "plant": "inkjet_plant_sim.main",
    "worker": "inkjet_region_worker.main",
    "dashboard": "inkjet_dashboard.main",
}


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


def spawn(
    service: str,
    env: dict[str, str],
    log_file: Path,
    *args: str,
    detach: bool = False,
    netns: str | None = None,
) -> subprocess.Popen[bytes]:
    """Start ``service`` with INKJET_* settings in ``env``, output appended to ``log_file``.

    ``detach`` puts it in its own session, so it outlives the command that started it;
    ``netns`` runs it in that network namespace (``ip netns exec``, which needs root and
    execs the service, so the process id is the service's).
    """
    log_file.parent.mkdir(parents=True, exist_ok=True)
    enter = ["ip", "netns", "exec", netns] if netns else []
    with open(log_file, "ab") as out:
        return subprocess.Popen(
            [*enter, sys.executable, "-m", SERVICES[service], *args],
            env={**os.environ, **env},
            stdout=out,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            start_new_session=detach,
        )


def terminate(pid: int) -> None:
    """Ask one process to stop (SIGTERM: it closes its session); no error if it is gone."""
    with contextlib.suppress(ProcessLookupError):
        os.kill(pid, signal.SIGTERM)


def alive(pid: int) -> bool:
    """The process runs: it exists and, where /proc tells, has not exited unreaped (a zombie
    waits for its parent — for a detached service, whatever reaps orphans, which may be slow)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return True
    return stat[stat.rindex(")") + 2 :].split(" ", 1)[0] != "Z"
