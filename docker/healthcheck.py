#!/usr/bin/env python3
"""Container healthcheck of the inkjet-dmpc services, from the kernel's socket table.

    inkjet-healthcheck listening [PORT]   the router: something listens on PORT
                                          (default: the port of INKJET_ROUTER_LISTEN, or 7447)
    inkjet-healthcheck connected          a client service: this container holds an established
                                          TCP link to the port of one of its INKJET_CONNECT
                                          endpoints, i.e. its Zenoh session reached the router

It reads /proc/net/tcp and /proc/net/tcp6 of the container's network namespace, so it sends
nothing on the network, opens no Zenoh session and leaves no trace in the router's log.
Exit status 0 means healthy, 1 unhealthy (with the reason on stdout, which Docker keeps in
`docker inspect` under .State.Health.Log).
"""

from __future__ import annotations

import os
import re
import sys
from pathlib import Path

LISTEN, ESTABLISHED = "0A", "01"
DEFAULT_PORT = 7447


def sockets() -> list[tuple[int, int, str]]:
    """(local port, remote port, state) of every TCP socket in this network namespace."""
    rows = []
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        path = Path(table)
        if not path.exists():
            continue
        for line in path.read_text().splitlines()[1:]:
            fields = line.split()
            if len(fields) < 4:
                continue
            local, remote, state = fields[1], fields[2], fields[3]
            rows.append(
                (int(local.rsplit(":", 1)[1], 16), int(remote.rsplit(":", 1)[1], 16), state)
            )
    return rows


def ports_of(endpoints: str) -> set[int]:
    """Ports of comma-separated Zenoh endpoints such as tcp/router:7447,tcp/[::1]:7448."""
    ports = set()
    for endpoint in endpoints.split(","):
        match = re.search(r":(\d+)(?:#.*)?$", endpoint.strip())
        if match:
            ports.add(int(match.group(1)))
    return ports


def main(argv: list[str]) -> int:
    mode = argv[1] if len(argv) > 1 else "connected"
    table = sockets()
    if mode == "listening":
        if len(argv) > 2:
            ports = {int(argv[2])}
        else:
            ports = ports_of(os.environ.get("INKJET_ROUTER_LISTEN", "")) or {DEFAULT_PORT}
        if any(local in ports and state == LISTEN for local, _, state in table):
            print(f"listening on port {', '.join(map(str, sorted(ports)))}")
            return 0
        print(f"nothing listens on port {', '.join(map(str, sorted(ports)))}")
        return 1
    if mode == "connected":
        endpoints = os.environ.get("INKJET_CONNECT", f"tcp/127.0.0.1:{DEFAULT_PORT}")
        ports = ports_of(endpoints) or {DEFAULT_PORT}
        if any(remote in ports and state == ESTABLISHED for _, remote, state in table):
            print(f"connected to the router ({endpoints})")
            return 0
        print(f"no established link to the router at {endpoints}")
        return 1
    print(f"unknown mode {mode!r}; use 'listening [PORT]' or 'connected'")
    return 2


if __name__ == "__main__":
    sys.exit(main(sys.argv))
