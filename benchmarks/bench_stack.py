"""From `docker stack deploy` to a finished job on a single-node swarm: how long a user waits.

Each run makes a fresh CA and certificates, turns them into secrets (docker/stack.sh secrets,
not timed), then times docker/stack.sh deploy until the coordinator answers and every
worker has joined, and from there the default job (the paper's T-shape, 60 × 60, 5 layers,
open loop and DMPC) submitted from the host until it is done; the stack, its volume and its
secrets are removed before the next run. Warm means the image is built and the engine is
a swarm manager; without a swarm it is initialised on loopback and left afterwards. The
image ships its compiled code (docker/fill-cache.sh), so new containers start warm.
Medians over ``--runs``::

    INKJET_IMAGE=inkjet-dmpc:latest uv run python benchmarks/bench_stack.py --runs 3
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import tempfile
import time
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

from inkjet.config import JobConfig
from inkjet.runtime.certs import create_cluster, hand_over
from inkjet.runtime.client import Client, Refused
from inkjet.runtime.processes import free_port
from inkjet.runtime.session import SessionSettings, close, open_session

from common import machine_line

REPO = Path(__file__).resolve().parents[1]
STACK_SH = REPO / "docker" / "stack.sh"
LABEL = "inkjet.printer"


def sh(*argv: str, env: dict[str, str] | None = None) -> str:
    """``argv``'s output; its error output in the exception if it fails."""
    result = subprocess.run(
        argv,
        capture_output=True,
        text=True,
        env={**os.environ, **(env or {})},
        timeout=600,
        check=False,
    )
    if result.returncode != 0:
        raise RuntimeError(f"{' '.join(argv)}: {result.stderr.strip()[-2000:]}")
    return result.stdout


def docker(*args: str) -> str:
    return sh("docker", *args)


def wait(condition: Callable[[], Any], what: str, limit: float = 600.0) -> Any:
    deadline = time.monotonic() + limit
    while not (value := condition()):
        if time.monotonic() > deadline:
            raise TimeoutError(f"no {what} within {limit:g} s")
        time.sleep(0.2)
    return value


def one_run(image: str, workers: int) -> tuple[float, float]:
    """(deploy until ready, submit until done) in seconds, for one fresh stack."""
    name = f"inkjetbench{uuid.uuid4().hex[:8]}"
    port = free_port()
    certs = Path(tempfile.mkdtemp(prefix="inkjet-bench-certs-"))
    hand_over(create_cluster(certs), "10001")
    env = {
        "INKJET_IMAGE": image,
        "INKJET_SECRETS": name,
        "INKJET_ROUTER_PORT": str(port),
        "INKJET_WORKERS": str(workers),
    }
    sh("bash", str(STACK_SH), "secrets", str(certs), env=env)
    session = None
    try:
        began = time.monotonic()
        sh("bash", str(STACK_SH), "deploy", name, env=env)
        settings = SessionSettings(
            connect=[f"tls/127.0.0.1:{port}"], certs=certs, open_attempts=120
        )
        session = open_session(settings, "bench client")
        client = Client(session, settings.keys, timeout=300)  # a cold coordinator compiles
        wait(client.coordinator_alive, "coordinator")

        def joined() -> bool:
            try:
                return len(client.call("workers")[0]["workers"]) == workers
            except (Refused, ConnectionError):
                return False

        wait(joined, f"{workers} workers")
        ready = time.monotonic()
        config = JobConfig().model_dump(mode="json")
        job_id = client.call("submit", config=config)[0]["job_id"]
        wait(
            lambda: client.call("status", job_id=job_id)[0]["job"]["status"] == "done",
            f"job {job_id} done",
        )
        return ready - began, time.monotonic() - ready
    finally:
        if session is not None:
            close(session, "bench client")
        remove(name)


def remove(name: str) -> None:
    docker("stack", "rm", name)
    label = f"label=com.docker.stack.namespace={name}"
    wait(lambda: not docker("ps", "-aq", "--filter", label).strip(), "containers gone", 120)
    wait(lambda: not docker("network", "ls", "-q", "--filter", label).strip(), "networks gone")
    docker("volume", "rm", *docker("volume", "ls", "-q", "--filter", label).split())
    docker("secret", "rm", *docker("secret", "ls", "-q", "--filter", f"name={name}-").split())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=int, default=3, help="fresh stacks to deploy (median)")
    parser.add_argument("--workers", type=int, default=3, help="region workers of each stack")
    parser.add_argument(
        "--image",
        default=os.environ.get("INKJET_IMAGE", "inkjet-dmpc:latest"),
        help="image of the services (default INKJET_IMAGE, else inkjet-dmpc:latest)",
    )
    args = parser.parse_args()
    state = docker("info", "--format", "{{.Swarm.LocalNodeState}}").strip()
    initialised = state == "inactive"
    if initialised:
        docker("swarm", "init", "--advertise-addr", "127.0.0.1")
    node = docker("info", "--format", "{{.Swarm.NodeID}}").strip()
    labels = json.loads(docker("node", "inspect", "-f", "{{json .Spec.Labels}}", node) or "{}")
    labelled = labels.get(LABEL) != "true"
    if labelled:
        docker("node", "update", "--label-add", f"{LABEL}=true", node)
    print(machine_line())
    print(f"image {args.image}, {args.workers} workers, default T-shape job (ol + dmpc)")
    totals = []
    try:
        for run in range(1, args.runs + 1):
            deploy, job = one_run(args.image, args.workers)
            totals.append(deploy + job)
            print(
                f"run {run}: deploy → ready {deploy:5.1f} s, job {job:5.1f} s, total "
                f"{deploy + job:5.1f} s",
                flush=True,
            )
    finally:
        if labelled and not initialised:  # leaving the swarm drops the label
            docker("node", "update", "--label-rm", LABEL, node)
        if initialised:
            docker("swarm", "leave", "--force")
    print(f"median deploy → job done: {statistics.median(totals):.1f} s over {len(totals)} runs")


if __name__ == "__main__":
    main()
