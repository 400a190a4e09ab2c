"""Commands on a cluster's jobs: submit, jobs, status, result, workers, cancel."""

from __future__ import annotations

import queue
import time
import uuid
from pathlib import Path, PurePosixPath
from typing import TYPE_CHECKING, Annotated, Any

import typer

from inkjet.cli.common import command_group, console, fail, print_table, progress_bar, reported
from inkjet.cli.connection import Connection, call, connects

if TYPE_CHECKING:  # loaded when a command connects, not for --help
    import zenoh

    from inkjet.runtime.client import Client
    from inkjet.runtime.messages import ProgressBody

app = command_group()

JobId = Annotated[
    str, typer.Argument(help="Job id, as printed by `inkjet submit` or `inkjet jobs`.")
]


@app.command()
@connects()
def submit(
    job_file: Annotated[Path, typer.Argument(help="Job YAML file (see `inkjet example-job`).")],
    connection: Connection,
    wait: Annotated[
        bool,
        typer.Option(
            help="Follow the job to its end with a progress bar; "
            "the exit code is then the job's (0 done, 1 failed, "
            "3 cancelled)."
        ),
    ] = True,
) -> None:
    """Validate JOB_FILE here, queue it on the cluster and follow its progress.

    The coordinator admits a job (checks its model, tiling and memory) before it queues it.
    The request carries an id of its own: when no answer comes within --timeout, the same
    request is asked again, which answers with the first one's job, never a second job.
    """

    from inkjet.config import ConfigError, load_job
    from inkjet.runtime.messages import EXIT_CODES, Kind, ProgressBody
    from inkjet.runtime.wire import DEFAULT_LIMITS, ProtocolError, decode

    with reported(ConfigError, prefix=f"{job_file} is not a valid job:\n"):
        job = load_job(job_file)
    with connection.api() as (session, client, settings):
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
        data = _admitted(client, job.model_dump(mode="json"), uuid.uuid4().hex)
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


def _admitted(client: Client, config: dict[str, Any], request_id: str) -> dict[str, Any]:
    """The coordinator's answer to the submit ``request_id``, asked until it is final.

    Admission may take longer than one call's timeout (a large bed's model and tiling):
    the request is then asked again, and a job still being admitted is shown as such.
    """
    from inkjet.runtime.client import NoCoordinator, Refused

    began, asked_again = time.monotonic(), False
    waiting = "submitting: the coordinator admits the job (model, tiling, memory) …"
    with console.status(waiting) as shown:
        while True:
            try:
                data = client.call("submit", config=config, request_id=request_id)[0]
            except Refused as err:
                raise fail(str(err)) from None
            except NoCoordinator as err:  # no answer in time: ask the same request again
                if not client.coordinator_alive():
                    raise fail(f"{err}, and the coordinator has gone") from None
                data = {"status": "admitting", "job_id": None}
            if data.get("status") != "admitting":
                return data
            what = f"job {data['job_id']}" if data.get("job_id") else "the job"
            if not asked_again:  # a line of its own too, where no status line is drawn
                console.print(f"{what} is still being admitted; asking again …")
                asked_again = True
            shown.update(
                f"{what} is still being admitted ({time.monotonic() - began:.0f} s): the "
                "coordinator checks its model, tiling and memory …"
            )
            time.sleep(1.0)


def _follow(
    client: Client, job_id: str, layers: int, updates: queue.Queue[ProgressBody]
) -> dict[str, Any]:
    """Progress bar from PROGRESS messages, and a status poll now and then as a backstop."""
    from inkjet.runtime.messages import TERMINAL

    with progress_bar() as progress:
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


@app.command()
@connects()
def jobs(connection: Connection) -> None:
    """List the cluster's jobs, oldest first."""
    data, _ = connection.request("jobs")
    from rich.table import Table

    table = Table("job", "name", "status", "layers", "submitted")
    for state in data["jobs"]:
        table.add_row(
            state["id"],
            state["name"],
            state["status"],
            f"{state['layers']} × {len(state['controllers'])}",
            state["submitted"],
        )
    print_table(table)


@app.command()
@connects()
def status(job_id: JobId, connection: Connection) -> None:
    """Show a job's status, how many layers of each controller are printed and, on a
    printer bridge, which scan file the running layer waits for and why the last was refused."""
    data, _ = connection.request("status", job_id=job_id)
    state = data["job"]
    done = ", ".join(f"{c} {n}/{state['layers']}" for c, n in data["layers_done"].items())
    typer.echo(
        f"{state['id']}: {state['status']} ({done})"
        + (f" — {state['reason']}" if state["reason"] else "")
    )
    if state.get("waiting"):
        typer.echo(f"  {state['waiting']}")


@app.command()
@connects(timeout=120.0)
def result(
    job_id: JobId,
    out: Annotated[
        Path, typer.Option(help="Directory to write the job's files to (created if missing).")
    ],
    connection: Connection,
) -> None:
    """Download a job's files: job.yaml, per-layer scans and patterns, metrics.json …"""
    data, files = connection.request("result", job_id=job_id)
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


@app.command()
@connects()
def workers(connection: Connection) -> None:
    """List live region workers and the regions each holds."""
    data, _ = connection.request("workers")
    from rich.table import Table

    table = Table("worker", f"regions of {data['job'] or 'no running job'}")
    for worker, regions in data["workers"].items():
        table.add_row(worker, " ".join(map(str, regions)) or "-")
    print_table(table)


@app.command()
@connects()
def cancel(job_id: JobId, connection: Connection) -> None:
    """Cancel a queued or running job."""
    data, _ = connection.request("cancel", job_id=job_id)
    console.print(f"{job_id}: {data['status']}")
