"""The compose project end to end: images built from nothing, services in containers.

A session fixture runs ``make images`` (which reuses whatever is up to date) and brings up
``compose.yaml`` under a unique project name with three region workers; everything it made
(containers, networks, the job-store volume, a second project) is removed at the end.
The host talks to the cluster only through the router's published port, exactly as a
user's ``inkjet submit --endpoint`` does. Each print is compared, layer by layer, with the
same job printed in this process by :func:`inkjet.printing.closed_loop.run_job`.

Needs a Docker engine, a compose tool (``docker compose`` or ``docker-compose``) and, for
the first run, network access to Debian's mirror and PyPI (for the images). Every test is
marked ``docker`` and skipped, with the reason, when the engine is unavailable; deselect
them with ``-m "not docker"``. INKJET_E2E_KEEP=1 leaves the project running afterwards.
"""

from __future__ import annotations

import http.client
import io
import json
import os
import re
import shutil
import ssl
import subprocess
import sys
import tempfile
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from helpers import (
    HEIGHTS_ACROSS_TILINGS_MM,
    PATTERN_ACROSS_TILINGS_PL,
    layer_number,
    wait_until,
)
from images import BUILD, LOG_DIR, compose_tool, docker_unavailable
from inkjet.config import ConfigError, JobConfig, parse_job
from inkjet.printing.closed_loop import PrintRun, run_job
from inkjet.runtime.certs import create_cluster, hand_over
from inkjet.runtime.client import Client, Refused
from inkjet.runtime.messages import Kind, ProgressBody
from inkjet.runtime.processes import free_port
from inkjet.runtime.session import SessionSettings, close, open_session
from inkjet.runtime.wire import DEFAULT_LIMITS, ProtocolError, decode

pytestmark = pytest.mark.docker

REPO = Path(__file__).resolve().parents[1]
COMPOSE_FILE = REPO / "compose.yaml"
REMOTE_FILE = REPO / "docker" / "compose.remote.yaml"
INKJET = str(Path(sys.executable).with_name("inkjet"))
NAMESPACE = "inkjet"
CONTAINER_USER = "10001"  # the image's user, who must read its key
IMAGE = os.environ.get("INKJET_IMAGE", "inkjet-dmpc:latest")  # what `make images` builds
WORKERS = 3
# A worker's sweeps cover its tile and a halo cut at HALO_TOLERANCE, and the tiles change
# with the assignment: the print equals one process's to the tolerances that follow from
# the halo (docs/model.md, "How far a halo reaches"), not to the last bit.
ATOL = {
    "heights": HEIGHTS_ACROSS_TILINGS_MM,
    "scan": HEIGHTS_ACROSS_TILINGS_MM,
    "pattern": PATTERN_ACROSS_TILINGS_PL,
}
FAULT_LAYERS = 40
"""Layers of a fault job: at about a second a layer, long enough that a container killed,
cut off or started after two layers acts while the job runs."""


# --- environment ------------------------------------------------------------------------------


def run(
    *args: str,
    check: bool = True,
    timeout: float = 180,
    env: dict[str, str] | None = None,
) -> subprocess.CompletedProcess[str]:
    result = subprocess.run(
        args,
        capture_output=True,
        text=True,
        timeout=timeout,
        env={**os.environ, "COLUMNS": "200", **(env or {})},  # rich wraps at 80 otherwise
        stdin=subprocess.DEVNULL,
    )
    if check and result.returncode != 0:
        raise AssertionError(
            f"{' '.join(args)} exited {result.returncode}:\n"
            f"{result.stdout[-3000:]}\n{result.stderr[-3000:]}"
        )
    return result


def host_gateway() -> str | None:
    """The host's address on the default bridge (what containers' host-gateway resolves to)."""
    out = run(
        "docker",
        "network",
        "inspect",
        "bridge",
        "-f",
        "{{range .IPAM.Config}}{{.Gateway}} {{end}}",
        check=False,
    ).stdout.split()
    if out:
        return out[0]
    if shutil.which("ip"):
        found = re.search(
            r"inet (\d+\.\d+\.\d+\.\d+)/",
            run("ip", "-4", "-o", "addr", "show", "dev", "docker0", check=False).stdout,
        )
        if found:
            return found.group(1)
    return None


def docker_logs(container: str) -> str:
    result = run("docker", "logs", container, check=False)
    return result.stdout + result.stderr


# --- the project ------------------------------------------------------------------------------


@dataclass
class ClusterApi:
    """A containerised cluster's published router endpoint and an API client on the host."""

    endpoint: str = ""
    certs: Path | None = None  # the client's certificate is here
    session: Any = None
    client: Client | None = None
    printer: Path | None = None  # the printer bridge's folder on the host (INKJET_PRINTER_DIR)
    progress: list[tuple[float, str, ProgressBody]] = field(default_factory=list)

    def connect(self, timeout: float = 30.0) -> None:
        """The API client; ``timeout`` bounds each call (a cold coordinator compiles first)."""
        settings = SessionSettings(
            connect=[self.endpoint],
            namespace=NAMESPACE,
            open_attempts=60,
            retry_seconds=1.0,
            certs=self.certs,
        )
        self.session = open_session(settings, "e2e client")
        self.client = Client(self.session, settings.keys, timeout=timeout)
        self.session.declare_subscriber(settings.keys.progress(), self._on_progress)

    def _on_progress(self, sample: Any) -> None:
        try:
            message = decode(sample.payload.to_bytes(), DEFAULT_LIMITS)
        except ProtocolError:
            return
        if message.kind is Kind.PROGRESS and isinstance(message.body, ProgressBody):
            self.progress.append((time.monotonic(), message.job or "", message.body))

    def api(self) -> Client:
        assert self.client is not None
        return self.client

    def live_workers(self) -> dict[str, list[int]]:
        try:
            return self.api().call("workers")[0]["workers"]
        except (Refused, ConnectionError):
            return {}

    def coordinator_alive(self) -> bool:
        return self.api().coordinator_alive()

    def status(self, job_id: str) -> dict[str, Any]:
        return self.api().call("status", job_id=job_id)[0]

    def submit(self, config: dict[str, Any]) -> str:
        return str(self.api().call("submit", config=config)[0]["job_id"])

    def wait_done(self, job_id: str, limit: float = 300.0) -> dict[str, Any]:
        def finished() -> dict[str, Any] | None:
            data = self.status(job_id)
            return data if data["job"]["status"] in ("done", "failed", "cancelled") else None

        data = wait_until(finished, f"job {job_id} to finish", limit, pause=1.0)
        assert data["job"]["status"] == "done", data
        return data

    def wait_layers(self, job_id: str, controller: str, layers: int) -> int:
        return wait_until(
            lambda: (n := self.status(job_id)["layers_done"][controller]) >= layers and n,
            f"{layers} {controller} layers of {job_id}",
            limit=180,
            pause=0.3,
        )

    def result_files(self, job_id: str) -> dict[str, bytes]:
        data, arrays = self.api().call("result", job_id=job_id)
        assert data["status"] == "done"
        return {name: array.tobytes() for name, array in arrays.items()}


@dataclass
class Project(ClusterApi):
    """One compose project, its published router endpoint and an API client on the host."""

    name: str = ""
    files: list[Path] = field(default_factory=list)
    env: dict[str, str] = field(default_factory=dict)

    def compose(
        self,
        *args: str,
        check: bool = True,
        timeout: float = 300,
    ) -> subprocess.CompletedProcess[str]:
        tool = compose_tool()
        assert tool is not None
        files = [arg for f in self.files for arg in ("-f", str(f))]
        return run(
            *tool, *files, "-p", self.name, *args, check=check, timeout=timeout, env=self.env
        )

    def containers(self, service: str) -> list[str]:
        return self.compose("ps", "-q", service).stdout.split()

    def network(self, name: str) -> str:
        return self.labelled("network", name)

    def volume(self, name: str) -> str:
        return self.labelled("volume", name)

    def labelled(self, kind: str, name: str) -> str:
        """The id of the project's one ``kind`` (network or volume) that compose named ``name``."""
        out = run(
            "docker",
            kind,
            "ls",
            "-q",
            "--filter",
            f"label=com.docker.compose.project={self.name}",
            "--filter",
            f"label=com.docker.compose.{kind}={name}",
        ).stdout.split()
        assert len(out) == 1, f"{kind} {name} of {self.name}: {out}"
        return out[0]

    def logs(self, service: str) -> str:
        result = self.compose("logs", "--no-color", service, check=False)
        return result.stdout + result.stderr

    def save_logs(self) -> Path:
        LOG_DIR.mkdir(parents=True, exist_ok=True)
        path = LOG_DIR / f"e2e-{self.name}.log"
        result = self.compose("logs", "--no-color", "--timestamps", check=False)
        path.write_text(result.stdout + result.stderr)
        return path

    def down(self) -> None:
        self.compose("down", "--volumes", "--remove-orphans", "--timeout", "10", check=False)
        leftovers = run(
            "docker",
            "ps",
            "-aq",
            "--filter",
            f"label=com.docker.compose.project={self.name}",
            check=False,
        )
        for container in leftovers.stdout.split():
            run("docker", "rm", "-f", "-v", container, check=False)

    def ensure_workers(self, count: int = WORKERS) -> None:
        """Exactly ``count`` worker containers, all running, all live at the coordinator."""
        self.compose(
            "up", "-d", "--no-recreate", "--scale", f"region_worker={count}", "region_worker"
        )
        for container in self.containers("region_worker"):
            run("docker", "start", container)
        wait_until(lambda: len(self.live_workers()) == count, f"{count} live workers", 90)


@pytest.fixture(scope="session")
def images() -> None:
    """`make images` (:mod:`images`: started when the suite was collected, in the
    background): from nothing the first time, REUSED afterwards."""
    reason = docker_unavailable()
    if reason:
        pytest.skip(f"Docker end-to-end tests skipped: {reason}")
    failure, seconds = BUILD.wait()
    if failure:
        pytest.fail(failure)
    print(f"\nmake images: {seconds:.0f} s from its start", file=sys.stderr)


@pytest.fixture(scope="session")
def cluster(images: None) -> Iterator[Project]:
    """compose.yaml up under a unique name, three workers, the router on a free host port."""
    gateway = host_gateway() or "127.0.0.1"
    port = free_port()
    certs = Path(tempfile.mkdtemp(prefix="inkjet-e2e-certs-"))
    hand_over(create_cluster(certs, hosts=[gateway]), CONTAINER_USER)
    printer = Path(tempfile.mkdtemp(prefix="inkjet-e2e-printer-"))
    printer.chmod(0o777)  # the containers' user writes there, as a printer's share allows
    project = Project(
        name=f"inkjete2e{uuid.uuid4().hex[:8]}",
        files=[COMPOSE_FILE],
        env={
            "INKJET_ROUTER_BIND": gateway,
            "INKJET_ROUTER_PORT": str(port),
            "INKJET_DASHBOARD_PORT": str(free_port()),
            "INKJET_LEASE_MS": "3000",
            "INKJET_CERTS_DIR": str(certs),
            "INKJET_PRINTER_DIR": str(printer),
        },
        endpoint=f"tls/{gateway}:{port}",
        certs=certs,
        printer=printer,
    )
    try:
        project.compose("up", "-d", "--scale", f"region_worker={WORKERS}")
        project.connect()
        wait_until(project.coordinator_alive, "the coordinator", 120)
        wait_until(lambda: len(project.live_workers()) == WORKERS, f"{WORKERS} workers", 120)
        yield project
    finally:
        if project.session is not None:
            close(project.session, "e2e client")
        saved = project.save_logs()
        print(f"\ncompose logs of {project.name}: {saved}", file=sys.stderr)
        if os.environ.get("INKJET_E2E_KEEP") != "1":
            project.down()
            shutil.rmtree(printer, ignore_errors=True)


@pytest.fixture
def steady(cluster: Project) -> Project:
    """The cluster as the tests expect it: three live workers."""
    cluster.ensure_workers(WORKERS)
    return cluster


# --- the jobs and their in-process prints -------------------------------------------------------


def default_job() -> dict[str, Any]:
    return JobConfig().model_dump(mode="json")


def fault_job(name: str) -> dict[str, Any]:
    """The T-shape with more layers and DMPC alone: long enough to interrupt mid-job."""
    data = default_job()
    data.update(name=name, compare_open_loop=False)
    data["part"]["layers"] = FAULT_LAYERS
    return data


@cache
def printed_here(job_yaml: str) -> dict[str, PrintRun]:
    return run_job(parse_job(yaml.safe_load(job_yaml)))


def in_process(config: dict[str, Any]) -> dict[str, PrintRun]:
    """The same job printed in this process (the name does not enter the print)."""
    return printed_here(yaml.safe_dump({**config, "name": "reference"}))


def assert_same_print(
    files: dict[str, bytes], runs: dict[str, PrintRun], bridged: bool = False
) -> None:
    """Every layer's pattern, heights and scan as in ``runs``; a bridged print knows no true
    heights, so its heights are its scans (docs/printers.md)."""
    for controller, run_ in runs.items():
        names = sorted(
            (n for n in files if re.fullmatch(rf"{controller}/layer_\d+\.npz", n)),
            key=layer_number,
        )
        assert len(names) == len(run_.layers), (controller, names)
        for name, record in zip(names, run_.layers, strict=True):
            with np.load(io.BytesIO(files[name])) as layer:
                iterations = f"{int(layer['iterations'])} iterations, here {record.iterations}"
                for what in ("pattern", "heights", "scan"):
                    expected = "scan" if bridged and what == "heights" else what
                    np.testing.assert_allclose(
                        layer[what].ravel(),
                        getattr(record, expected),
                        rtol=0,
                        atol=ATOL[what],
                        err_msg=f"{name} ({iterations}): {what} differs from the in-process print",
                    )


def fault_job_under_way(project: ClusterApi, name: str) -> tuple[dict[str, PrintRun], str]:
    """The fault job ``name`` printed here, then submitted and run for two layers: the
    in-process print and the job's id."""
    config = fault_job(name)
    reference = in_process(config)
    job_id = project.submit(config)
    project.wait_layers(job_id, "dmpc", 2)
    return reference, job_id


def region_holders_until_it_ends(project: ClusterApi, job_id: str) -> set[str]:
    """Every worker seen holding a region while ``job_id`` runs, watched until it ends."""
    holders: set[str] = set()

    def ended() -> bool:
        holders.update(w for w, regions in project.live_workers().items() if regions)
        return project.status(job_id)["job"]["status"] in ("done", "failed", "cancelled")

    wait_until(ended, f"job {job_id} to end", 300, pause=0.5)
    return holders


def progress_of(project: ClusterApi, job_id: str, since: float) -> list[ProgressBody]:
    return [body for t, job, body in list(project.progress) if job == job_id and t >= since]


# --- the tests ----------------------------------------------------------------------------------


def test_default_t_shape_submitted_from_the_host_matches_the_in_process_print(
    steady: Project, tmp_path: Path
) -> None:
    job_file = tmp_path / "job.yaml"
    job_file.write_text(run(INKJET, "example-job").stdout)
    cli_env = {
        "INKJET_CONNECT": steady.endpoint,
        "INKJET_NAMESPACE": NAMESPACE,
        "INKJET_CERTS": str(steady.certs),
    }
    submitted = run(INKJET, "submit", str(job_file), timeout=600, env=cli_env)
    job_id = submitted.stdout.strip().splitlines()[-1]
    assert f"job {job_id} done" in submitted.stderr, submitted.stderr[-2000:]
    flags = ["--endpoint", steady.endpoint, "--namespace", NAMESPACE, "--certs", str(steady.certs)]
    status = run(INKJET, "status", job_id, *flags)
    assert "done (ol 5/5, dmpc 5/5)" in status.stdout
    out = tmp_path / "result"
    run(
        INKJET,
        "result",
        job_id,
        "--out",
        str(out),
        *flags,
        timeout=300,
    )
    assert (out / "metrics.json").is_file() and (out / "final_profile.png").is_file()
    files = {str(p.relative_to(out)): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    assert_same_print(files, in_process(default_job()))


def test_a_worker_killed_mid_job_is_replaced_and_the_print_is_unchanged(steady: Project) -> None:
    reference, job_id = fault_job_under_way(steady, "kill-worker")
    holders = [w for w, regions in steady.live_workers().items() if regions]
    assert holders, "no worker holds a region mid-job"
    victim = steady.containers("region_worker")[0]
    run("docker", "kill", victim)
    assert steady.status(job_id)["layers_done"]["dmpc"] < FAULT_LAYERS, "job ended too soon"
    steady.wait_done(job_id)
    assert re.search(r"worker \S+ is gone", steady.logs("coordinator"))
    assert_same_print(steady.result_files(job_id), reference)


def test_a_coordinator_stopped_mid_job_resumes_from_its_last_completed_layer(
    steady: Project,
) -> None:
    reference, job_id = fault_job_under_way(steady, "restart-coordinator")
    steady.compose("stop", "--timeout", "20", "coordinator")
    assert "it resumes when the coordinator restarts" in steady.logs("coordinator")
    # The job store is on the named volume: count the layers it holds while nothing runs.
    listing = run(
        "docker",
        "run",
        "--rm",
        "--network",
        "none",
        "-v",
        f"{steady.volume('jobs')}:/state:ro",
        IMAGE,
        "ls",
        f"/state/jobs/{job_id}/dmpc",
    ).stdout.split()
    stored = sum(1 for name in listing if re.fullmatch(r"layer_\d{3}\.npz", name))
    assert 2 <= stored < FAULT_LAYERS, listing
    restarted = time.monotonic()
    steady.compose("start", "coordinator")
    wait_until(steady.coordinator_alive, "the restarted coordinator", 120)
    steady.wait_done(job_id)
    assert f"job {job_id}: resuming" in steady.logs("coordinator")
    resumed = [b for b in progress_of(steady, job_id, restarted) if b.message.startswith("dmpc")]
    assert resumed, "no progress after the restart"
    first = int(re.match(r"dmpc layer (\d+)/", resumed[0].message).group(1))
    assert first == stored + 1, f"resumed at layer {first}, {stored} were stored"
    assert_same_print(steady.result_files(job_id), reference)


def test_workers_scaled_up_mid_job_take_regions_and_the_print_is_unchanged(steady: Project) -> None:
    before = set(steady.live_workers())
    reference, job_id = fault_job_under_way(steady, "scale-up")
    steady.compose("up", "-d", "--no-recreate", "--scale", "region_worker=6", "region_worker")
    newcomers_with_regions = region_holders_until_it_ends(steady, job_id) - before
    steady.wait_done(job_id)
    assert len(steady.live_workers()) == 6
    assert newcomers_with_regions, "no worker that joined mid-job was given a region"
    assert_same_print(steady.result_files(job_id), reference)


def test_a_worker_cut_off_the_network_and_reconnected_rejoins_and_the_print_is_unchanged(
    steady: Project,
) -> None:
    reference, job_id = fault_job_under_way(steady, "disconnect")
    network, victim = steady.network("cluster"), steady.containers("region_worker")[0]
    run("docker", "network", "disconnect", network, victim)
    try:
        wait_until(
            lambda: len(steady.live_workers()) == WORKERS - 1,
            "the coordinator to notice the cut-off worker",
            60,
        )
        assert steady.status(job_id)["layers_done"]["dmpc"] < FAULT_LAYERS, "job ended too soon"
    finally:
        run("docker", "network", "connect", network, victim)
    steady.wait_done(job_id)
    assert_same_print(steady.result_files(job_id), reference)
    wait_until(lambda: len(steady.live_workers()) == WORKERS, "the worker to rejoin", 90)


def test_a_job_with_bad_fields_is_refused_with_the_local_message(
    steady: Project, tmp_path: Path
) -> None:
    bad = default_job()
    bad["grid"]["nx"] = 1
    bad["controller"]["horizon"] = 0
    with pytest.raises(ConfigError) as local:
        parse_job(bad)
    with pytest.raises(Refused) as remote:  # past the CLI's own check, to the coordinator
        steady.api().call("submit", config=bad)
    assert str(remote.value) == f"invalid job:\n{local.value}"
    job_file = tmp_path / "bad.yaml"
    job_file.write_text(yaml.safe_dump(bad))
    validated = run(INKJET, "validate", str(job_file), check=False)
    submitted = run(
        INKJET,
        "submit",
        str(job_file),
        "--endpoint",
        steady.endpoint,
        "--namespace",
        NAMESPACE,
        "--certs",
        str(steady.certs),
        check=False,
    )
    assert validated.returncode == submitted.returncode == 2
    for line in str(local.value).splitlines():
        assert line.strip() in validated.stderr and line.strip() in submitted.stderr, line


@pytest.mark.parametrize("endpoint", ["tls/router:7999", "tls/no-such-router:7447"])
def test_a_service_given_a_wrong_router_endpoint_says_so_and_retries(
    steady: Project, endpoint: str
) -> None:
    started = steady.compose(
        "run",
        "-d",
        "--no-deps",
        "-e",
        f"INKJET_CONNECT={endpoint}",
        "-e",
        "INKJET_OPEN_ATTEMPTS=3",
        "-e",
        "INKJET_RETRY_SECONDS=0.5",
        "region_worker",
        "inkjet-region-worker",
    ).stdout.split()
    container = started[-1]
    try:
        run("docker", "wait", container, timeout=120)
        logs = docker_logs(container)
    finally:
        run("docker", "rm", "-f", container, check=False)
    retries = re.findall(
        rf"cannot reach a Zenoh router at {re.escape(endpoint)} .*retrying "
        r"in 0\.5 s \(attempt (\d) of 3\)",
        logs,
    )
    assert retries == ["1", "2"], logs[-3000:]
    assert f"no Zenoh router at {endpoint} after 3 attempts" in logs, logs[-3000:]


def test_workers_of_a_second_project_join_only_through_the_published_endpoint(
    steady: Project,
) -> None:
    host, _, port = steady.endpoint.removeprefix("tls/").rpartition(":")
    if host.startswith("127."):
        pytest.skip("the router is published on loopback only: containers cannot reach it")
    remote = Project(
        name=f"{steady.name}remote",
        files=[REMOTE_FILE],
        env={
            "INKJET_CONNECT": f"tls/host.docker.internal:{port}",
            "INKJET_CERTS_DIR": str(steady.certs),
        },
    )
    try:
        remote.compose("up", "-d", "--scale", "region_worker=2")
        wait_until(lambda: len(steady.live_workers()) == WORKERS + 2, "the remote workers", 90)
        outsider = remote.containers("region_worker")[0]
        # Not on the cluster's network: its names do not resolve there.
        lookup = run("docker", "exec", outsider, "getent", "hosts", "router", check=False)
        assert lookup.returncode != 0, lookup.stdout
        networks = run(
            "docker",
            "inspect",
            "-f",
            "{{range $n, $_ := .NetworkSettings.Networks}}{{$n}} {{end}}",
            outsider,
        ).stdout.split()
        assert networks and all(n.startswith(remote.name) for n in networks), networks
        config = fault_job("remote-workers")
        config["part"]["layers"] = 4
        # five columns of regions: the tiling then has a tile for each of the five workers
        config["controller"]["regions"] = [WORKERS + 2, 1]
        before = set(steady.live_workers())
        job_id = steady.submit(config)
        holders = region_holders_until_it_ends(steady, job_id)
        steady.wait_done(job_id)
        assert len(holders) == len(before) == WORKERS + 2
        assert_same_print(steady.result_files(job_id), in_process(config))
    finally:
        remote.save_logs()
        remote.down()
    wait_until(lambda: len(steady.live_workers()) == WORKERS, "the remote workers to leave", 60)


def test_services_stop_cleanly_on_sigterm(steady: Project) -> None:
    """Exit code 0, not SIGKILL's 137 after the 15 s grace; how long services take to stop
    is measured by ``benchmarks/bench_shutdown.py``."""
    victim = steady.containers("region_worker")[-1]
    run("docker", "stop", "--time", "15", victim)
    state = run("docker", "inspect", "-f", "{{.State.ExitCode}}", victim).stdout.strip()
    assert state == "0", f"exit code {state}: the worker ignored SIGTERM until SIGKILL"
    logs = docker_logs(victim)
    assert "received SIGTERM, shutting down" in logs and "Zenoh session closed" in logs


def dashboard_get(project: Project, path: str, user: str | None) -> tuple[int, bytes]:
    """GET ``path`` from the compose dashboard on the host, showing ``user``'s certificate."""
    assert project.certs is not None
    context = ssl.create_default_context(cafile=str(project.certs / "ca.pem"))
    if user is not None:
        context.load_cert_chain(project.certs / f"{user}.pem", project.certs / f"{user}.key")
    port = int(project.env["INKJET_DASHBOARD_PORT"])
    connection = http.client.HTTPSConnection("127.0.0.1", port, context=context, timeout=10)
    try:
        connection.request("GET", path)
        response = connection.getresponse()
        return response.status, response.read()
    finally:
        connection.close()


def test_the_dashboard_container_serves_users_by_their_certificates(steady: Project) -> None:
    """The dashboard's container, with only the viewer's certificate, answers the host's
    127.0.0.1 over HTTPS (its certificate checked against the cluster's CA) for a user's
    certificate, and refuses a connection without one."""

    def answered() -> tuple[int, bytes] | None:
        try:
            return dashboard_get(steady, "/api/jobs", "client")
        except (OSError, http.client.HTTPException):
            return None

    status, body = wait_until(answered, "the dashboard", 120, pause=1.0)
    assert status == 200 and "jobs" in json.loads(body)
    assert dashboard_get(steady, "/api/me", "client") == (
        200,
        b'{"user": "client", "admin": false}',
    )
    with pytest.raises((ssl.SSLError, ConnectionResetError)):
        dashboard_get(steady, "/api/me", None)


def test_a_bridged_print_on_the_cluster_with_a_test_printer_container_equals_the_plant_sims(
    steady: Project,
) -> None:
    """The plant-sim bridges to the printer's folder (INKJET_PRINTER_DIR, /srv/printer in
    its container); the test printer runs in a container of its own with no network, sharing
    only that folder. The print equals the plant-sim's emulator print of the same job."""
    config = JobConfig.model_validate(
        {
            "name": "bridged",
            "seed": 7,
            "grid": {"nx": 24, "ny": 20},
            "part": {"shape": "square", "layers": 3},
            "controller": {"regions": [2, 2], "horizon": 2},
            "plant": {
                "kind": "bridge",
                "bridge": {"dir": "/srv/printer", "timeout_s": 300},
                "printer": {"drop_levels_pl": {"volume_pl": 78.125, "max_drops": 12}},
            },
        }
    ).model_dump(mode="json")
    emulated = {**config, "plant": {**config["plant"], "kind": "sim"}}
    reference = in_process(emulated)
    assert steady.printer is not None
    (steady.printer / "job.yaml").write_text(yaml.safe_dump(config))
    printer = f"{steady.name}-test-printer"
    run(
        "docker", "run", "-d", "--name", printer, "--user", CONTAINER_USER,
        "--network", "none", "--read-only", "--tmpfs", "/tmp", "--cap-drop", "ALL",
        "-v", f"{steady.printer}:/srv/printer", IMAGE,
        "inkjet", "test-printer", "/srv/printer", "--job", "/srv/printer/job.yaml",
    )  # fmt: skip
    try:
        job_id = steady.submit(config)
        steady.wait_done(job_id)
        logs = run("docker", "logs", printer)
        printed = logs.stdout + logs.stderr
    finally:
        run("docker", "rm", "-f", printer, check=False)
    assert_same_print(steady.result_files(job_id), reference, bridged=True)
    for controller in ("ol", "dmpc"):
        for layer in range(config["part"]["layers"]):
            assert f"{job_id}_{controller}_layer_{layer:03d}_levels.png" in printed, printed
