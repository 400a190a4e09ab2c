"""``inkjet cluster``: a local cluster on loopback (up, down) and any cluster's certificates."""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from enum import StrEnum
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from inkjet.cli.common import LOCAL_CLUSTER, command_group, console, fail, reported
from inkjet.runtime.roles import ROLES

if TYPE_CHECKING:
    import zenoh

    from inkjet.runtime.session import SessionSettings

app = command_group(
    help="Start or stop a local cluster on loopback (state in .inkjet/).", no_args_is_help=True
)
LOGS = LOCAL_CLUSTER / "logs"


class WorkerMode(StrEnum):
    client = "client"
    peer = "peer"


@app.command("up")
def cluster_up(
    workers: Annotated[int, typer.Option(min=1, max=64, help="Region workers to start.")] = 4,
    port: Annotated[
        int,
        typer.Option(min=0, max=65535, help="Router TCP port on 127.0.0.1; 0 picks a free one."),
    ] = 0,
    namespace: Annotated[
        str, typer.Option(help="Key-expression namespace of this cluster.")
    ] = "inkjet",
    lease_ms: Annotated[
        int,
        typer.Option(min=500, help="Zenoh lease (ms): how soon a dead or hung worker is noticed."),
    ] = 3000,
    wait: Annotated[
        float, typer.Option(help="Seconds to wait for every service to report in.")
    ] = 120.0,
    worker_mode: Annotated[
        WorkerMode,
        typer.Option(
            help="Zenoh mode of the workers: client (all traffic through the router) or peer "
            "(halos go directly between workers; the router introduces them).",
        ),
    ] = WorkerMode.client,
    insecure: Annotated[
        bool,
        typer.Option(
            help="Plain TCP with no certificates and no access control: anyone who reaches "
            "the port can watch, submit and disturb jobs. For experiments only (no dashboard).",
        ),
    ] = False,
    dashboard: Annotated[
        bool,
        typer.Option(
            help="Start the dashboard, a live web view on https://127.0.0.1:DASHBOARD_PORT/ "
            "for browsers showing a user's certificate (docs/dashboard.md); off with "
            "--insecure.",
        ),
    ] = True,
    dashboard_port: Annotated[
        int,
        typer.Option(
            min=0, max=65535, help="The dashboard's HTTPS port on 127.0.0.1; 0 picks a free one."
        ),
    ] = 0,
) -> None:
    """Start router, coordinator, plant-sim and WORKERS region workers on 127.0.0.1.

    Secure by default: mutual TLS on every link with certificates from .inkjet/certs
    (made on first use), and the router grants each role only what it needs.
    """
    from inkjet.runtime import local_cluster
    from inkjet.runtime.session import SessionSettings, close, open_session

    with reported(RuntimeError, ValueError):
        state = local_cluster.up(
            LOCAL_CLUSTER,
            workers,
            port or None,
            namespace,
            lease_ms,
            worker_mode.value,
            not insecure,
            dashboard_port if dashboard and not insecure else None,
        )
    console.print(
        f"starting a cluster on {state.endpoint}: {', '.join(state.processes)} (logs in {LOGS})"
    )
    if not local_cluster.wait_listening(state.port, wait):
        raise fail(
            f"the router did not start listening on {state.endpoint}; see {LOGS / 'router.log'}",
            1,
        )
    settings = SessionSettings(
        connect=[state.endpoint], namespace=namespace, open_attempts=30, certs=state.certs
    )
    try:
        session = open_session(settings, "inkjet cli")
    except ConnectionError as err:
        raise fail(f"{err}; see {LOGS / 'router.log'}") from None
    try:
        with console.status("waiting for the services to report in …") as shown:
            began = time.monotonic()

            def waiting_for(missing: list[str]) -> None:
                shown.update(
                    f"waiting for {', '.join(missing)} to report in "
                    f"({time.monotonic() - began:.0f} s) …"
                )

            missing = _wait_ready(session, settings, workers, wait, waiting_for)
    finally:
        close(session, "inkjet cli")
    page_port = state.dashboard_port
    if page_port is not None and not local_cluster.wait_listening(page_port, wait):
        missing.append("the dashboard")
    if missing:
        raise fail(f"not ready after {wait:g} s: {', '.join(missing)}; see the logs in {LOGS}", 1)
    console.print(
        f"cluster up: coordinator, plant-sim and {workers} workers on "
        f"{state.endpoint}, namespace {namespace!r}"
    )
    if state.dashboard:
        console.print(
            f"dashboard: {state.dashboard} (import a user's certificate into the browser: "
            "`inkjet cluster certs .inkjet/certs --user NAME --browser`)"
        )


def _wait_ready(
    session: zenoh.Session,
    settings: SessionSettings,
    workers: int,
    wait: float,
    waiting_for: Callable[[list[str]], None],
) -> list[str]:
    """What has not reported in (liveliness tokens) when ready or after ``wait`` seconds;
    ``waiting_for`` hears what is still missing after each look."""
    keys = settings.keys
    deadline = time.monotonic() + wait
    while True:
        missing = []
        for what, key in (("coordinator", keys.coordinator_alive), ("plant-sim", keys.plant_alive)):
            if not any(r.ok for r in session.liveliness().get(key, timeout=2.0)):
                missing.append(what)
        live = sum(1 for r in session.liveliness().get(keys.workers_alive, timeout=2.0) if r.ok)
        if live < workers:
            missing.append(f"{workers - live} of {workers} workers")
        if not missing or time.monotonic() > deadline:
            return missing
        waiting_for(missing)
        time.sleep(0.5)


@app.command("down")
def cluster_down(
    grace: Annotated[
        float,
        typer.Option(help="Seconds each service gets to close its session before it is killed."),
    ] = 20.0,
) -> None:
    """Stop the processes `inkjet cluster up` started (recorded in .inkjet/cluster.json)."""
    from inkjet.runtime import local_cluster

    with console.status("stopping the cluster …") as shown:
        began = time.monotonic()

        def waiting(left: list[str]) -> None:
            shown.update(
                f"stopping: {', '.join(left)} closing ({time.monotonic() - began:.0f} s) …"
            )

        stopped = local_cluster.down(LOCAL_CLUSTER, grace, waiting)
    console.print(f"stopped {', '.join(stopped)}" if stopped else "no local cluster is running")


@app.command("certs")
def cluster_certs(
    directory: Annotated[
        Path, typer.Argument(help="Where the CA and the certificates go (or are).")
    ],
    issue: Annotated[
        str | None,
        typer.Option(
            help=f"Only issue one certificate for this role ({', '.join(ROLES)}) with the CA "
            "already in DIRECTORY, e.g. for a worker on a new host.",
        ),
    ] = None,
    user: Annotated[
        str | None,
        typer.Option(
            help="Only issue a client certificate for this user (its common name), e.g. "
            "alice, or admin, who may act on every job; a local cluster admits every user "
            "whose certificate DIRECTORY holds, a router those in INKJET_ROUTER_USERS.",
        ),
    ] = None,
    out: Annotated[
        Path | None,
        typer.Option(help="With --issue or --user: write the certificate, key and ca.pem here."),
    ] = None,
    host: Annotated[
        list[str] | None,
        typer.Option(
            help="A name or address the router is reached by, besides localhost, 127.0.0.1, "
            "router and host.docker.internal (repeat for several).",
        ),
    ] = None,
    owner: Annotated[
        str | None,
        typer.Option(
            help="UID[:GID] to own the files, e.g. 10001 for the containers' user (needs root).",
        ),
    ] = None,
    force: Annotated[
        bool, typer.Option(help="Make a new CA even if DIRECTORY has one (revokes all others).")
    ] = False,
    browser: Annotated[
        bool,
        typer.Option(
            help="With --user: also write USER.p12 (PKCS#12) for a browser to import, to show "
            "the dashboard; its password comes from INKJET_P12_PASSWORD or is asked for.",
        ),
    ] = False,
) -> None:
    """Create the cluster's CA and one certificate per role (router, coordinator, worker,
    plant-sim, client), or issue one more with --issue.

    Each certificate's common name is its role, which the router's access control reads.
    Keys are written readable by their owner only; keep ca.key off the cluster's hosts.
    """
    from inkjet.runtime.certs import (
        CertificateError,
        check_user,
        create_cluster,
        export_browser,
        hand_over,
    )
    from inkjet.runtime.certs import issue as issue_certificate

    with reported(CertificateError):
        if browser and not user:
            raise CertificateError("--browser exports a user's certificate: give --user NAME")
        name = check_user(user) if user else issue
        if name:
            if name not in ROLES and not user:
                raise CertificateError(f"--issue {name!r}: a role is one of {', '.join(ROLES)}")
            identity = issue_certificate(directory, name, out, host or ())
            if owner:
                hand_over([identity], owner)
            console.print(f"issued {identity.certificate} and {identity.key} (CA {identity.ca})")
            if user:
                _note_restart(directory, name)
            if browser:
                password = os.environ.get("INKJET_P12_PASSWORD") or typer.prompt(
                    f"password for {name}.p12", hide_input=True, confirmation_prompt=True
                )
                p12 = export_browser(identity, password.encode())
                console.print(f"wrote {p12}: import it into the browser to open the dashboard")
            return
        if (directory / "ca.key").exists() and not force:
            raise fail(
                f"{directory} already holds a CA; --issue ROLE adds a certificate, --force "
                "replaces the CA (every certificate it signed stops working)"
            )
        made = create_cluster(directory, host or ())
        if owner:
            hand_over(made, owner)
    console.print(
        f"created a CA and {len(made)} certificates in {directory}: "
        + ", ".join(p.certificate.name for p in made)
    )


def _note_restart(directory: Path, user: str) -> None:
    """Say so when the local cluster running on ``directory``'s certificates cannot admit
    ``user`` yet: its router admits the users it found at start."""
    from inkjet.runtime import local_cluster

    state = local_cluster.read_state(LOCAL_CLUSTER)
    if (
        state is None
        or not state.certs
        or Path(state.certs).resolve() != directory.resolve()
        or user in state.users
        or not local_cluster.running(state)
    ):
        return
    console.print(
        f"[yellow]note:[/yellow] the local cluster admits {user!r} once restarted: "
        "`inkjet cluster down && inkjet cluster up` (its ports stay the same)",
        soft_wrap=True,
    )
