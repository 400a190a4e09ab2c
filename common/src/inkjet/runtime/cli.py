"""Cluster commands of the ``inkjet`` CLI: cluster up/down, submit, jobs, status, result,
workers, cancel.

Every command that talks to the cluster takes ``--endpoint`` (env INKJET_CONNECT) and
``--namespace`` (env INKJET_NAMESPACE); without them it uses the cluster recorded in
``.inkjet/cluster.json`` by ``inkjet cluster up``, else tcp/127.0.0.1:7447.
"""

from __future__ import annotations

import queue
import time
from collections.abc import Iterator
from contextlib import contextmanager
from enum import StrEnum
from pathlib import Path, PurePosixPath
from typing import Annotated, Any

import typer
import zenoh
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from inkjet.config import ConfigError, load_job
from inkjet.runtime import cluster
from inkjet.runtime.certs import ROLES, CertificateError, check_user, create_cluster, hand_over
from inkjet.runtime.certs import issue as issue_certificate
from inkjet.runtime.client import Client, NoCoordinator, Refused
from inkjet.runtime.keys import DEFAULT_USER
from inkjet.runtime.messages import EXIT_CODES, TERMINAL, Kind, ProgressBody
from inkjet.runtime.session import DEFAULT_ENDPOINT, SessionSettings, close, open_session
from inkjet.runtime.wire import DEFAULT_LIMITS, ProtocolError, decode

console = Console(stderr=True)
ROOT = Path(".inkjet")

Endpoint = Annotated[
    str | None,
    typer.Option(
        envvar="INKJET_CONNECT",
        help="Zenoh router endpoint(s) of the cluster, comma-separated "
        "(default: the cluster in .inkjet/cluster.json, else tcp/127.0.0.1:7447).",
    ),
]
Namespace = Annotated[
    str | None,
    typer.Option(
        envvar="INKJET_NAMESPACE",
        help="Key-expression namespace of the cluster (default: the "
        "one in .inkjet/cluster.json, else 'inkjet').",
    ),
]
Certs = Annotated[
    Path | None,
    typer.Option(
        envvar="INKJET_CERTS",
        help="Directory with the cluster's ca.pem and a client certificate (client.pem, "
        "client.key) for a tls/ endpoint (default: the cluster in .inkjet/cluster.json).",
    ),
]
User = Annotated[
    str | None,
    typer.Option(
        envvar="INKJET_USER",
        help="Your user: the client certificate USER.pem in --certs, and the owner of the "
        "jobs you submit; others' jobs are out of reach unless you are 'admin' "
        "(default: client).",
    ),
]
Timeout = Annotated[float, typer.Option(help="Seconds to wait for the coordinator to answer.")]
JobId = Annotated[
    str, typer.Argument(help="Job id, as printed by `inkjet submit` or `inkjet jobs`.")
]


class WorkerMode(StrEnum):
    client = "client"
    peer = "peer"


def fail(message: str, code: int = 2) -> typer.Exit:
    console.print(f"[red]error:[/red] {message}", highlight=False)
    return typer.Exit(code)


def connection(
    endpoint: str | None,
    namespace: str | None,
    certs: Path | None = None,
    user: str | None = None,
) -> SessionSettings:
    """Explicit option or env first, then the local cluster's record, then the defaults."""
    recorded = cluster.read_state(ROOT)
    if recorded is not None and not endpoint:
        certs = certs or (Path(recorded.certs) if recorded.certs else None)
    try:
        return SessionSettings(
            connect=endpoint or (recorded.endpoint if recorded else DEFAULT_ENDPOINT),
            namespace=namespace or (recorded.namespace if recorded else "inkjet"),
            certs=certs,
            user=user or DEFAULT_USER,
            open_attempts=3,
            retry_seconds=1.0,
        )
    except ValueError as err:
        raise fail(str(err)) from None


@contextmanager
def api(
    endpoint: str | None,
    namespace: str | None,
    certs: Path | None,
    user: str | None,
    timeout: float,
) -> Iterator[tuple[zenoh.Session, Client, SessionSettings]]:
    """A session and API client; a clear error if no router or coordinator is there."""
    settings = connection(endpoint, namespace, certs, user)
    try:
        session = open_session(settings, "inkjet cli")
    except ConnectionError as err:
        raise fail(str(err)) from None
    try:
        client = Client(session, settings.keys, timeout, settings.limits, settings.user)
        if not client.coordinator_alive():
            raise fail(
                f"no coordinator is running on {', '.join(settings.connect)} (namespace "
                f"{settings.namespace!r}); start a cluster with `inkjet cluster up`"
            )
        yield session, client, settings
    finally:
        close(session, "inkjet cli")


def call(client: Client, action: Any, **kwargs: Any) -> tuple[dict, dict]:
    try:
        return client.call(action, **kwargs)
    except Refused as err:
        raise fail(str(err)) from None
    except NoCoordinator as err:
        raise fail(str(err)) from None


def register(app: typer.Typer) -> None:
    """Add the cluster commands to the ``inkjet`` app."""
    group = typer.Typer(
        help="Start or stop a local cluster on loopback (state in .inkjet/).", no_args_is_help=True
    )
    app.add_typer(group, name="cluster")
    group.command("up")(cluster_up)
    group.command("down")(cluster_down)
    group.command("certs")(cluster_certs)
    for command in (submit, jobs, status, result, workers, cancel):
        app.command()(command)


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
) -> None:
    """Create the cluster's CA and one certificate per role (router, coordinator, worker,
    plant-sim, client), or issue one more with --issue.

    Each certificate's common name is its role, which the router's access control reads.
    Keys are written readable by their owner only; keep ca.key off the cluster's hosts.
    """
    try:
        if issue or user:
            name = check_user(user) if user else issue
            if name not in ROLES and not user:
                raise CertificateError(f"--issue {name!r}: a role is one of {', '.join(ROLES)}")
            identity = issue_certificate(directory, name, out, host or ())
            if owner:
                hand_over([identity], owner)
            console.print(f"issued {identity.certificate} and {identity.key} (CA {identity.ca})")
            return
        if (directory / "ca.key").exists() and not force:
            raise fail(
                f"{directory} already holds a CA; --issue ROLE adds a certificate, --force "
                "replaces the CA (every certificate it signed stops working)"
            )
        made = create_cluster(directory, host or ())
        if owner:
            hand_over(made, owner)
    except CertificateError as err:
        raise fail(str(err)) from None
    console.print(
        f"created a CA and {len(made)} certificates in {directory}: "
        + ", ".join(p.certificate.name for p in made)
    )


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
            "the port can watch, submit and disturb jobs. For experiments only.",
        ),
    ] = False,
) -> None:
    """Start router, coordinator, plant-sim and WORKERS region workers on 127.0.0.1.

    Secure by default: mutual TLS on every link with certificates from .inkjet/certs
    (made on first use), and the router grants each role only what it needs.
    """
    try:
        state = cluster.up(
            ROOT, workers, port or None, namespace, lease_ms, worker_mode.value, not insecure
        )
    except (RuntimeError, ValueError) as err:
        raise fail(str(err)) from None
    console.print(
        f"starting a cluster on {state.endpoint}: {', '.join(state.processes)} "
        f"(logs in {ROOT / 'logs'})"
    )
    if not cluster.wait_listening(int(state.endpoint.rsplit(":", 1)[1]), wait):
        raise fail(
            f"the router did not start listening on {state.endpoint}; see "
            f"{ROOT / 'logs' / 'router.log'}",
            1,
        )
    settings = SessionSettings(
        connect=[state.endpoint], namespace=namespace, open_attempts=30, certs=state.certs
    )
    try:
        session = open_session(settings, "inkjet cli")
    except ConnectionError as err:
        raise fail(f"{err}; see {ROOT / 'logs' / 'router.log'}") from None
    try:
        missing = _wait_ready(session, settings, workers, wait)
    finally:
        close(session, "inkjet cli")
    if missing:
        raise fail(
            f"not ready after {wait:g} s: {', '.join(missing)}; see the logs in {ROOT / 'logs'}", 1
        )
    console.print(
        f"cluster up: coordinator, plant-sim and {workers} workers on "
        f"{state.endpoint}, namespace {namespace!r}"
    )


def _wait_ready(
    session: zenoh.Session, settings: SessionSettings, workers: int, wait: float
) -> list[str]:
    """What has not reported in (liveliness tokens) when ready or after ``wait`` seconds."""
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
        time.sleep(0.5)


def cluster_down(
    grace: Annotated[
        float,
        typer.Option(help="Seconds each service gets to close its session before it is killed."),
    ] = 20.0,
) -> None:
    """Stop the processes `inkjet cluster up` started (recorded in .inkjet/cluster.json)."""
    stopped = cluster.down(ROOT, grace)
    console.print(f"stopped {', '.join(stopped)}" if stopped else "no local cluster is running")


def submit(
    job_file: Annotated[Path, typer.Argument(help="Job YAML file (see `inkjet example-job`).")],
    endpoint: Endpoint = None,
    namespace: Namespace = None,
    certs: Certs = None,
    user: User = None,
    wait: Annotated[
        bool,
        typer.Option(
            help="Follow the job to its end with a progress bar; "
            "the exit code is then the job's (0 done, 1 failed, "
            "3 cancelled)."
        ),
    ] = True,
    timeout: Timeout = 30.0,
) -> None:
    """Validate JOB_FILE here, queue it on the cluster and follow its progress."""
    try:
        job = load_job(job_file)
    except ConfigError as err:
        raise fail(f"{job_file} is not a valid job:\n{err}") from None
    with api(endpoint, namespace, certs, user, timeout) as (session, client, settings):
        updates: queue.Queue[ProgressBody] = queue.Queue()
        job_id: list[str] = []

        def on_progress(sample: zenoh.Sample) -> None:
            try:
                message = decode(sample.payload.to_bytes(), DEFAULT_LIMITS)
            except ProtocolError:
                return
            if (
                message.kind is Kind.PROGRESS
                and job_id
                and message.job == job_id[0]
                and isinstance(message.body, ProgressBody)
            ):
                updates.put(message.body)

        subscriber = session.declare_subscriber(settings.keys.progress(), on_progress)
        data, _ = call(client, "submit", config=job.model_dump(mode="json"))
        job_id.append(data["job_id"])
        typer.echo(data["job_id"])
        console.print(f"queued {data['job_id']}")
        if not wait:
            return
        try:
            final = _follow(client, data["job_id"], int(data["layers"]), updates)
        except KeyboardInterrupt:
            console.print(f"stopped following; the job goes on (inkjet status {job_id[0]})")
            raise typer.Exit(130) from None
        finally:
            subscriber.undeclare()
    console.print(
        f"job {job_id[0]} {final['status']}"
        + (f": {final['reason']}" if final.get("reason") else "")
    )
    raise typer.Exit(EXIT_CODES.get(final["status"], 1))


def _follow(client: Client, job_id: str, layers: int, updates: queue.Queue[ProgressBody]) -> dict:
    """Progress bar from PROGRESS messages, and a status poll now and then as a backstop."""
    progress = Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[status]}"),
        TimeElapsedColumn(),
        console=console,
    )
    with progress:
        task = progress.add_task(job_id, total=layers, status="queued")
        while True:
            try:
                body = updates.get(timeout=2.0)
                progress.update(task, completed=body.layers_done, status=body.message)
                if body.status not in TERMINAL:
                    continue
            except queue.Empty:
                pass
            data, _ = call(client, "status", job_id=job_id)
            state = data["job"]
            progress.update(task, completed=sum(data["layers_done"].values()))
            if state["status"] in TERMINAL:
                return state


def jobs(
    endpoint: Endpoint = None,
    namespace: Namespace = None,
    certs: Certs = None,
    user: User = None,
    timeout: Timeout = 30.0,
) -> None:
    """List the cluster's jobs, oldest first."""
    with api(endpoint, namespace, certs, user, timeout) as (_, client, _settings):
        data, _ = call(client, "jobs")
    table = Table("job", "name", "status", "layers", "submitted")
    for state in data["jobs"]:
        table.add_row(
            state["id"],
            state["name"],
            state["status"],
            f"{state['layers']} × {len(state['controllers'])}",
            state["submitted"],
        )
    Console().print(table)


def status(
    job_id: JobId,
    endpoint: Endpoint = None,
    namespace: Namespace = None,
    certs: Certs = None,
    user: User = None,
    timeout: Timeout = 30.0,
) -> None:
    """Show a job's status and how many layers of each controller are printed."""
    with api(endpoint, namespace, certs, user, timeout) as (_, client, _settings):
        data, _ = call(client, "status", job_id=job_id)
    state = data["job"]
    done = ", ".join(f"{c} {n}/{state['layers']}" for c, n in data["layers_done"].items())
    typer.echo(
        f"{state['id']}: {state['status']} ({done})"
        + (f" — {state['reason']}" if state["reason"] else "")
    )


def result(
    job_id: JobId,
    out: Annotated[
        Path, typer.Option(help="Directory to write the job's files to (created if missing).")
    ],
    endpoint: Endpoint = None,
    namespace: Namespace = None,
    certs: Certs = None,
    user: User = None,
    timeout: Timeout = 120.0,
) -> None:
    """Download a job's files: job.yaml, per-layer scans and patterns, metrics.json …"""
    with api(endpoint, namespace, certs, user, timeout) as (_, client, _settings):
        data, files = call(client, "result", job_id=job_id)
    for name, content in files.items():
        relative = PurePosixPath(name)
        if relative.is_absolute() or ".." in relative.parts:
            raise fail(f"refusing to write {name!r} outside {out}")
        target = out / relative
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_bytes(content.tobytes())
    console.print(f"{len(files)} files of {job_id} ({data['status']}) in {out}/")
    if data["status"] != "done":
        console.print(
            f"[yellow]note:[/yellow] the job is {data['status']}; the files are what it has so far"
        )


def workers(
    endpoint: Endpoint = None,
    namespace: Namespace = None,
    certs: Certs = None,
    user: User = None,
    timeout: Timeout = 30.0,
) -> None:
    """List live region workers and the regions each holds."""
    with api(endpoint, namespace, certs, user, timeout) as (_, client, _settings):
        data, _ = call(client, "workers")
    table = Table("worker", f"regions of {data['job'] or 'no running job'}")
    for worker, regions in data["workers"].items():
        table.add_row(worker, " ".join(map(str, regions)) or "-")
    Console().print(table)


def cancel(
    job_id: JobId,
    endpoint: Endpoint = None,
    namespace: Namespace = None,
    certs: Certs = None,
    user: User = None,
    timeout: Timeout = 30.0,
) -> None:
    """Cancel a queued or running job."""
    with api(endpoint, namespace, certs, user, timeout) as (_, client, _settings):
        data, _ = call(client, "cancel", job_id=job_id)
    console.print(f"{job_id}: {data['status']}")
