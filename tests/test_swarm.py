"""The Swarm stack (compose.yaml + docker/stack.yaml) on a single-node swarm, changed by the
orchestrator while a job runs: workers scaled up and down, a rolling restart, the
coordinator's task killed. Each print is compared with the in-process print, as the compose
tests do, whose helpers these reuse.

The module joins the engine to a swarm only if it is in none (``docker swarm init`` on
loopback) and leaves it afterwards; a node label, secrets, the stack and its volume that it
made are removed at the end even when a test fails. The image is ``INKJET_IMAGE`` (default
``inkjet-dmpc:latest``), built by ``make images`` when missing. Marked ``swarm``; skipped
with the reason where no Docker engine answers or it is a swarm's worker node.
INKJET_E2E_KEEP=1 leaves the stack running.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import tempfile
import uuid
from collections.abc import Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import pytest
from helpers import wait_until
from inkjet.printing.closed_loop import PrintRun
from inkjet.runtime.certs import create_cluster, hand_over
from inkjet.runtime.processes import free_port
from inkjet.runtime.session import close
from test_compose_e2e import (
    CONTAINER_USER,
    IMAGE,
    LOG_DIR,
    REPO,
    ClusterApi,
    assert_same_print,
    fault_job,
    images,  # noqa: F401 (the fixture)
    in_process,
    run,
)

pytestmark = pytest.mark.swarm

STACK_SH = REPO / "docker" / "stack.sh"
WORKERS = 3
PRINTER_LABEL = "inkjet.printer"
MAX_ATTEMPTS = 3  # docker/stack.yaml's restart_policy
LAYERS = 90
"""Layers of a job changed mid-way: at one to two seconds a layer, longer than containers
take to start and join on a busy node (over a minute here)."""
REFERENCE = ThreadPoolExecutor(max_workers=1)
"""Prints the in-process reference while the stack prints the job."""
GW_BRIDGE = "docker_gwbridge"
"""The bridge network a swarm's first task makes on a node, which leaving the swarm keeps."""
DONE = ("Failed", "Shutdown", "Complete", "Rejected", "Orphaned", "Remove")
"""The states `docker service ps` shows for a task that will not run again."""


# --- the swarm and the stack ----------------------------------------------------------------------


def swarm_state() -> tuple[str, bool]:
    """This engine's swarm state (inactive, active, …) and whether it is a manager."""
    out = run("docker", "info", "--format", "{{.Swarm.LocalNodeState}} {{.Swarm.ControlAvailable}}")
    state, manager = out.stdout.split()
    return state, manager == "true"


@pytest.fixture(scope="module")
def swarm(images: None) -> Iterator[str]:  # noqa: F811 (the fixture imported above)
    """A swarm this engine manages, its node labelled as the printer's host; the node's id.

    Only what this fixture changed is undone: the label if it added it, the swarm (and its
    gateway bridge) if it created it."""
    state, manager = swarm_state()
    if state not in ("inactive", "active"):
        pytest.skip(f"this engine's swarm is {state}: the stack needs a working swarm")
    if state == "active" and not manager:
        pytest.skip("this engine is a swarm worker: a stack is deployed from a manager")
    initialised = state == "inactive"
    bridged = bool(run("docker", "network", "ls", "-q", "--filter", f"name=^{GW_BRIDGE}$").stdout)
    if initialised:
        run("docker", "swarm", "init", "--advertise-addr", "127.0.0.1")
    labelled = False
    try:
        node = run("docker", "info", "--format", "{{.Swarm.NodeID}}").stdout.strip()
        labels = run("docker", "node", "inspect", "-f", "{{json .Spec.Labels}}", node).stdout
        if json.loads(labels or "{}").get(PRINTER_LABEL) != "true":
            run("docker", "node", "update", "--label-add", f"{PRINTER_LABEL}=true", node)
            labelled = True
        yield node
    finally:
        if labelled:
            run("docker", "node", "update", "--label-rm", PRINTER_LABEL, node, check=False)
        if initialised:
            run("docker", "swarm", "leave", "--force", check=False)
            if not bridged:  # made by the swarm's first task, left behind by leaving it
                run("docker", "network", "rm", GW_BRIDGE, check=False)


@dataclass
class Stack(ClusterApi):
    """A deployed stack: its name, the prefix of its secrets and what it was deployed with."""

    name: str = ""
    prefix: str = ""
    env: dict[str, str] | None = None

    def service(self, name: str) -> str:
        return f"{self.name}_{name}"

    def stack_sh(self, *args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
        return run("bash", str(STACK_SH), *args, check=check, timeout=300, env=self.env)

    def containers(self, service: str) -> list[str]:
        """The running containers of ``service`` on this node."""
        label = f"label=com.docker.swarm.service.name={self.service(service)}"
        return run("docker", "ps", "-q", "--filter", label).stdout.split()

    def tasks(self, service: str) -> list[dict[str, str]]:
        """Every task of ``service`` that Swarm keeps, newest first, as `docker service ps`."""
        out = run(
            "docker",
            "service",
            "ps",
            "--no-trunc",
            "--format",
            "{{json .}}",
            self.service(service),
        ).stdout
        return [json.loads(line) for line in out.splitlines()]

    def logs(self, service: str) -> str:
        result = run("docker", "service", "logs", "--raw", self.service(service), check=False)
        return result.stdout + result.stderr

    def save_logs(self) -> Path:
        LOG_DIR.mkdir(parents=True, exist_ok=True)
        path = LOG_DIR / f"swarm-{self.name}.log"
        services = ("router", "coordinator", "plant_sim", "region_worker")
        path.write_text("".join(f"=== {s}\n{self.logs(s)}" for s in services))
        return path

    def live_count(self, count: int, what: str) -> None:
        wait_until(lambda: len(self.live_workers()) == count, what, 180, pause=0.5)

    def remove_networks(self, label: str) -> bool:
        """Removes the stack's networks that are left; whether none is left."""
        networks = run("docker", "network", "ls", "-q", "--filter", label).stdout.split()
        if networks:
            run("docker", "network", "rm", *networks, check=False)
        return not run("docker", "network", "ls", "-q", "--filter", label).stdout.split()

    def remove(self) -> None:
        """The stack, then (once its containers are gone) its volumes and secrets."""
        run("docker", "stack", "rm", self.name, check=False)
        label = f"label=com.docker.stack.namespace={self.name}"
        wait_until(
            lambda: not run("docker", "ps", "-a", "-q", "--filter", label).stdout,
            f"the containers of {self.name} to go",
            120,
            pause=1.0,
        )
        # `docker stack rm` tries a network once: one still in use by a leaving container
        # stays for good (moby/moby#30064), so what is left is removed here, now that nothing
        # uses it; a network the engine still will not let go is reported, not failed on: the
        # prints were checked, and leaving a swarm this module made removes its networks
        try:
            wait_until(
                lambda: self.remove_networks(label), f"the networks of {self.name} to go", 120, 1.0
            )
        except AssertionError as stuck:
            print(f"\n{stuck}: left to the engine", file=sys.stderr)
        volumes = run("docker", "volume", "ls", "-q", "--filter", label).stdout.split()
        if volumes:  # the job store
            run("docker", "volume", "rm", *volumes, check=False)
        secrets = run("docker", "secret", "ls", "-q", "--filter", f"name={self.prefix}-").stdout
        if secrets.split():
            run("docker", "secret", "rm", *secrets.split(), check=False)


@pytest.fixture(scope="module")
def stack(swarm: str) -> Iterator[Stack]:
    """docker/stack.sh secrets and deploy: the stack under a unique name, three workers, the
    router on a free host port; its API client on the host connected through that port."""
    name = f"inkjetswarm{uuid.uuid4().hex[:8]}"
    port = free_port()
    certs = Path(tempfile.mkdtemp(prefix="inkjet-swarm-certs-"))
    hand_over(create_cluster(certs), CONTAINER_USER)
    deployed = Stack(
        endpoint=f"tls/127.0.0.1:{port}",
        certs=certs,
        name=name,
        prefix=name,
        env={
            "INKJET_IMAGE": IMAGE,
            "INKJET_SECRETS": name,
            "INKJET_ROUTER_PORT": str(port),
            "INKJET_WORKERS": str(WORKERS),
            "INKJET_LEASE_MS": "3000",
        },
    )
    try:
        deployed.stack_sh("secrets", str(certs))
        deployed.stack_sh("deploy", name)
        # the first call of all waits for the coordinator to compile what a job needs
        deployed.connect(timeout=300)
        wait_until(deployed.coordinator_alive, "the coordinator", 180)
        deployed.live_count(WORKERS, f"{WORKERS} workers")
        yield deployed
    finally:
        if deployed.session is not None:
            close(deployed.session, "swarm test client")
        print(f"\nservice logs of {name}: {deployed.save_logs()}", file=sys.stderr)
        if os.environ.get("INKJET_E2E_KEEP") != "1":
            deployed.remove()


@pytest.fixture
def steady(stack: Stack) -> Stack:
    """The stack as the tests expect it: three workers, all live at the coordinator."""
    run("docker", "service", "scale", "--detach", f"{stack.service('region_worker')}={WORKERS}")
    stack.live_count(WORKERS, f"{WORKERS} live workers")
    return stack


def job_under_way(stack: Stack, name: str) -> tuple[Future[dict[str, PrintRun]], str]:
    """A long fault job submitted and run for two layers: the in-process print (computed
    meanwhile, once for every test: the name does not enter it) and the job's id."""
    config = fault_job(name)
    config["part"]["layers"] = LAYERS
    reference = REFERENCE.submit(in_process, config)
    job_id = stack.submit(config)
    stack.wait_layers(job_id, "dmpc", 2)
    return reference, job_id


def running(stack: Stack, job_id: str) -> bool:
    """The job has layers left to print (so a change seen now landed mid-job)."""
    data = stack.status(job_id)
    return data["job"]["status"] == "running" and data["layers_done"]["dmpc"] < LAYERS


# --- orchestrated changes during a job ------------------------------------------------------------


def test_workers_scaled_up_then_down_mid_job_and_the_print_is_unchanged(steady: Stack) -> None:
    before = set(steady.live_workers())
    reference, job_id = job_under_way(steady, "swarm-scale")
    workers = steady.service("region_worker")
    # six: the 3 × 3 regions then make tiles of two regions, where five would still make
    # three columns and leave the newcomers idle
    run("docker", "service", "scale", "--detach", f"{workers}=6")

    def a_newcomer_holds_regions() -> bool:
        return any(w not in before and r for w, r in steady.live_workers().items())

    wait_until(a_newcomer_holds_regions, "a worker started mid-job to hold regions", 180, 0.5)
    assert running(steady, job_id), "the job ended before the scale-up landed"
    run("docker", "service", "scale", "--detach", f"{workers}=2")
    steady.live_count(2, "two workers after the scale-down")
    assert running(steady, job_id), "the job ended before the scale-down landed"
    steady.wait_done(job_id, limit=600)
    assert_same_print(steady.result_files(job_id), reference.result())


def test_a_rolling_restart_of_the_workers_mid_job_leaves_the_print_unchanged(
    steady: Stack,
) -> None:
    """`docker service update --force` replaces the workers one at a time, each successor
    healthy before its predecessor stops; on a busy node the last may come after the job."""
    before = set(steady.live_workers())
    reference, job_id = job_under_way(steady, "swarm-rolling")
    workers = steady.service("region_worker")
    run("docker", "service", "update", "--force", "--detach", workers)

    def replaced_mid_job() -> bool:
        live = steady.live_workers()
        return bool(before - set(live)) and any(w not in before and r for w, r in live.items())

    wait_until(replaced_mid_job, "a worker replaced, its successor holding regions", 240, 0.5)
    assert running(steady, job_id), "the job ended before the rolling restart replaced a worker"
    steady.wait_done(job_id, limit=600)
    assert_same_print(steady.result_files(job_id), reference.result())

    def update_state() -> str:
        return run(
            "docker", "service", "inspect", "-f", "{{.UpdateStatus.State}}", workers
        ).stdout.strip()

    wait_until(lambda: update_state() == "completed", "the rolling restart to complete", 300, 1)
    after = set(steady.live_workers())
    assert len(after) == WORKERS and not after & before, (before, after)


def test_the_coordinator_s_task_killed_mid_job_is_restarted_and_resumes_from_its_store(
    steady: Stack,
) -> None:
    reference, job_id = job_under_way(steady, "swarm-kill-coordinator")
    (victim,) = steady.containers("coordinator")
    assert running(steady, job_id), "the job ended before the coordinator was killed"
    run("docker", "kill", victim)
    wait_until(
        lambda: [c for c in steady.containers("coordinator") if c != victim],
        "Swarm to start another coordinator task",
        120,
        1.0,
    )
    wait_until(steady.coordinator_alive, "the restarted coordinator", 180)
    steady.wait_done(job_id, limit=600)
    tasks = steady.tasks("coordinator")
    assert any("non-zero exit (137)" in t["Error"] for t in tasks), tasks
    assert f"job {job_id}: resuming" in steady.logs("coordinator")
    assert_same_print(steady.result_files(job_id), reference.result())


# --- bad input ------------------------------------------------------------------------------------


def test_a_deploy_without_the_secrets_names_the_missing_ones(stack: Stack) -> None:
    absent = f"{stack.prefix}-absent"
    env = {**(stack.env or {}), "INKJET_SECRETS": absent}
    result = run("bash", str(STACK_SH), "deploy", f"{stack.name}x", check=False, env=env)
    assert result.returncode != 0
    assert f"missing secrets: {absent}-ca.pem {absent}-router.pem" in result.stderr
    plain = run(
        "docker",
        "stack",
        "deploy",
        "--resolve-image",
        "never",
        "-c",
        str(REPO / "compose.yaml"),
        "-c",
        str(REPO / "docker" / "stack.yaml"),
        f"{stack.name}x",
        check=False,
        env=env,
    )
    try:
        assert plain.returncode != 0
        assert re.search(rf"secret not found: {re.escape(absent)}-\S+", plain.stderr), plain.stderr
    finally:
        run("docker", "stack", "rm", f"{stack.name}x", check=False)


def test_a_worker_given_another_role_s_certificate_fails_visibly_and_stops_retrying(
    stack: Stack,
) -> None:
    """The last test: it leaves the stack's workers failed."""
    workers = stack.service("region_worker")
    target = "/run/inkjet/certs/worker.pem"
    run(
        "docker",
        "service",
        "update",
        "--detach",
        "--replicas",
        "1",
        "--update-order",
        "stop-first",
        "--update-failure-action",
        "continue",
        "--secret-rm",
        f"{stack.prefix}-worker.pem",
        "--secret-add",
        f"source={stack.prefix}-plant-sim.pem,target={target},uid=10001,gid=10001,mode=0400",
        workers,
    )

    def failed_for_good() -> list[dict[str, str]] | None:
        tasks = [t for t in stack.tasks("region_worker") if "non-zero exit (2)" in t["Error"]]
        alive = [t for t in stack.tasks("region_worker") if not t["CurrentState"].startswith(DONE)]
        return tasks if len(tasks) > MAX_ATTEMPTS and not alive else None

    failed = wait_until(failed_for_good, "the restart policy to give up", 240, 1.0)
    assert len(failed) == MAX_ATTEMPTS + 1, failed
    assert all(t["CurrentState"].startswith("Failed") for t in failed), failed
    logs = stack.logs("region_worker")
    assert f"bad settings: {target} is the certificate of 'plant-sim', not of 'worker'" in logs, (
        logs[-3000:]
    )
