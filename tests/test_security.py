"""A secure cluster keeps out who has no certificate and lets each role do only its part.

The cluster runs as processes (``inkjet cluster up``'s default: mutual TLS, access control
at the router). Denied messages vanish silently, so every rule is checked by behaviour: a
spy holding a role that may receive a key sees the legitimate messages on it and never the
forged ones; a denied query is not answered; and the job disturbed all along prints
exactly what one process prints.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest
import zenoh
from helpers import SMALL_JOB, StartCluster, assert_same_maps, job_document, layers_of, wait_until
from inkjet.config import JobConfig
from inkjet.printing.closed_loop import run_job
from inkjet.runtime import local_cluster
from inkjet.runtime.certs import Identity, create_ca, issue
from inkjet.runtime.client import Client, NoCoordinator, Refused
from inkjet.runtime.keys import Keys
from inkjet.runtime.messages import Kind, StepBody
from inkjet.runtime.session import zenoh_config
from inkjet.runtime.wire import Message, decode, encode

pytestmark = pytest.mark.cluster
NAMESPACE = "sectest"
KEYS = Keys(NAMESPACE)


USERS = ("alice", "bob", "admin")


@pytest.fixture(scope="module")
def secure(start_cluster: StartCluster) -> Iterator[tuple[local_cluster.ClusterState, Client]]:
    with start_cluster(NAMESPACE, users=USERS) as running:
        yield running.state, running.client


def connect_config(endpoint: str, identity: Identity | None) -> zenoh.Config:
    config = zenoh_config("client", [endpoint], [], 2000, identity=identity)
    config.insert_json5("connect/timeout_ms", "3000")
    return config


@contextmanager
def session_as(state, role: str) -> Iterator[zenoh.Session]:
    """A session holding the cluster's certificate of ``role``."""
    session = zenoh.open(connect_config(state.endpoint, Identity.of(Path(state.certs), role)))
    try:
        yield session
    finally:
        session.close()


def job(**changes) -> dict:
    twelve_layers = {"name": "sec", "seed": 5, "grid": {"nx": 16, "ny": 16},
                     "part": {"layers": 12}, "compare_open_loop": False}  # fmt: skip
    return job_document(SMALL_JOB, twelve_layers, changes)


def test_the_router_listens_on_tls_only(secure) -> None:
    state, _ = secure
    assert state.endpoint.startswith("tls/")
    router_log = Path(state.certs).parent / "logs" / "router.log"
    # the router logs its listener just after it opens it, which is what `up` waits for
    wait_until(
        lambda: "mutual TLS, access control by role" in router_log.read_text(),
        "the router to log its listener",
    )


@pytest.mark.parametrize("who", ["no certificate", "another CA's certificate", "plain tcp"])
def test_a_session_without_the_cluster_s_certificate_cannot_connect(
    secure, who: str, tmp_path: Path
) -> None:
    state, _ = secure
    if who == "no certificate":
        config = connect_config(state.endpoint, None)
        config.insert_json5("transport/link/protocols", '["tls"]')
        config.insert_json5(
            "transport/link/tls/root_ca_certificate", json.dumps(f"{state.certs}/ca.pem")
        )
    elif who == "another CA's certificate":
        create_ca(tmp_path)
        config = connect_config(state.endpoint, issue(tmp_path, "client"))
    else:
        config = connect_config(state.endpoint.replace("tls/", "tcp/"), None)
    with pytest.raises(zenoh.ZError):
        zenoh.open(config).close()


class Spy:
    """Receives on ``key`` with ``role``'s rights and records every sender it sees."""

    def __init__(self, session: zenoh.Session, key: str) -> None:
        self.senders: list[str] = []
        self._subscriber = session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            self.senders.append(decode(sample.payload.to_bytes()).sender)
        except ValueError:
            self.senders.append("(undecodable)")


def forged_step(job_id: str, layer: int) -> bytes:
    body = StepBody(gamma=1e9, stop=True)
    return encode(
        Message(Kind.STEP, job=job_id, layer=layer, iteration=1, sender="forger", body=body)
    )


def test_each_role_does_only_its_part_during_a_running_job(secure) -> None:
    state, client = secure
    config = job()
    job_id = client.call("submit", config=config)[0]["job_id"]
    wait_until(
        lambda: client.call("status", job_id=job_id)[0]["layers_done"]["dmpc"] >= 1,
        "the job to run",
    )
    step_key = KEYS.layer_key(Kind.STEP, job_id, "*")
    price_key = KEYS.layer_key(Kind.GRADIENT, job_id, "*", "*")
    with (
        session_as(state, "worker") as spy_session,
        session_as(state, "worker") as worker,
        session_as(state, "client") as intruder,
        session_as(state, "plant-sim") as plant,
    ):
        steps, prices = Spy(spy_session, step_key), Spy(spy_session, price_key)
        assigns = Spy(spy_session, KEYS.assign("*"))
        # a worker may not use the API: submit, cancel and results go unanswered
        as_worker = Client(worker, KEYS, timeout=2.0)
        for action, kwargs in (
            ("submit", {"config": job(name="sneaky")}),
            ("cancel", {"job_id": job_id}),
            ("result", {"job_id": job_id}),
            ("jobs", {}),
        ):
            with pytest.raises(NoCoordinator):
                as_worker.call(action, **kwargs)
        for layer in range(12):  # steps from a worker, and from a client; prices from a client
            worker.put(KEYS.layer_key(Kind.STEP, job_id, layer), forged_step(job_id, layer))
            intruder.put(KEYS.layer_key(Kind.STEP, job_id, layer), forged_step(job_id, layer))
            intruder.put(
                KEYS.layer_key(Kind.GRADIENT, job_id, layer, 0), forged_step(job_id, layer)
            )
        plant.put(KEYS.assign("worker-1"), forged_step(job_id, 0))  # a plant may not assign
        # and a plant may not ask the coordinator anything either
        with pytest.raises(NoCoordinator):
            Client(plant, KEYS, timeout=2.0).call("cancel", job_id=job_id)
        wait_until(
            lambda: client.call("status", job_id=job_id)[0]["job"]["status"] == "done",
            "the job to finish",
        )
    assert steps.senders and set(steps.senders) == {"coordinator"}, "spy saw the real steps"
    assert "forger" not in prices.senders
    assert "forger" not in assigns.senders
    _, files = client.call("result", job_id=job_id)
    expected = run_job(JobConfig.model_validate(config))["dmpc"]
    stored = layers_of(files, "dmpc")
    assert len(stored) == len(expected.layers)
    for record, layer in zip(expected.layers, stored, strict=True):
        assert_same_maps(layer, record)


def test_a_job_is_its_owner_s_and_the_admin_s_only(secure) -> None:
    state, _ = secure
    with (
        session_as(state, "alice") as alice_session,
        session_as(state, "bob") as bob_session,
        session_as(state, "admin") as admin_session,
    ):
        alice = Client(alice_session, KEYS, timeout=30, user="alice")
        bob = Client(bob_session, KEYS, timeout=30, user="bob")
        admin = Client(admin_session, KEYS, timeout=30, user="admin")
        job_id = alice.call("submit", config=job(name="alices", part={"layers": 40}))[0]["job_id"]
        assert alice.call("status", job_id=job_id)[0]["job"]["owner"] == "alice"
        for action in ("status", "cancel", "result"):
            with pytest.raises(Refused, match="is not yours"):
                bob.call(action, job_id=job_id)
        assert job_id not in {j["id"] for j in bob.call("jobs")[0]["jobs"]}
        assert job_id in {j["id"] for j in admin.call("jobs")[0]["jobs"]}
        # bob's certificate may not ask under alice's name: the router drops the query
        as_alice = Client(bob_session, KEYS, timeout=2.0, user="alice")
        with pytest.raises(NoCoordinator):
            as_alice.call("cancel", job_id=job_id)
        assert admin.call("cancel", job_id=job_id)[0]["status"] in ("cancelled", "cancelling")
        wait_until(
            lambda: alice.call("status", job_id=job_id)[0]["job"]["status"] == "cancelled",
            "the admin's cancel",
        )


def test_the_viewer_reads_and_cancels_for_users_but_cannot_drive_a_job(secure) -> None:
    """The dashboard's role asks under any user's name what it shows (jobs, status,
    preview, workers), the results it hands on, and cancels; it cannot submit or touch the
    solve, and the coordinator gives it only what the user it names may have."""
    state, _ = secure
    with (
        session_as(state, "alice") as alice_session,
        session_as(state, "viewer") as viewer,
        session_as(state, "viewer") as viewer_spy,
        session_as(state, "worker") as spy_session,
    ):
        alice = Client(alice_session, KEYS, timeout=30, user="alice")
        job_id = alice.call("submit", config=job(name="watched", part={"layers": 40}))[0]["job_id"]
        for_alice = Client(viewer, KEYS, timeout=30, user="alice")
        progress = Spy(viewer_spy, KEYS.progress(job_id))
        steps_seen_by_viewer = Spy(viewer_spy, KEYS.layer_key(Kind.STEP, job_id, "*"))
        steps = Spy(spy_session, KEYS.layer_key(Kind.STEP, job_id, "*"))
        wait_until(
            lambda: for_alice.call("status", job_id=job_id)[0]["layers_done"]["dmpc"] >= 2,
            "the job to run, as the viewer sees it",
        )
        assert job_id in {j["id"] for j in for_alice.call("jobs")[0]["jobs"]}
        data, arrays = for_alice.call("preview", job_id=job_id)
        assert data["job"]["owner"] == "alice" and data["layer"] is not None
        assert set(arrays) == {"heights", "error", "pattern"} and arrays["heights"].std() > 0
        assert for_alice.call("workers")[0]["job"] == job_id
        fetched = for_alice.call("result", job_id=job_id)[1]  # what the dashboard hands on
        own = alice.call("result", job_id=job_id)[1]
        for path in ("job.yaml", "dmpc/layer_000.npz", "dmpc/layer_001.npz"):
            assert fetched[path].tobytes() == own[path].tobytes(), path
        # the coordinator applies the named user's ownership to the viewer too
        as_bob = Client(viewer, KEYS, timeout=30, user="bob")
        for action in ("preview", "result"):
            with pytest.raises(Refused, match="is not yours"):
                as_bob.call(action, job_id=job_id)
        with pytest.raises(NoCoordinator):
            Client(viewer, KEYS, timeout=2.0, user="alice").call(
                "submit", config=job(name="from-viewer")
            )
        for layer in range(40):
            viewer.put(KEYS.layer_key(Kind.STEP, job_id, layer), forged_step(job_id, layer))
            viewer.put(KEYS.layer_key(Kind.GRADIENT, job_id, layer, 0), forged_step(job_id, layer))
        wait_until(lambda: len(steps.senders) > 3, "steps for the worker spy")
        assert for_alice.call("cancel", job_id=job_id)[0]["status"] == "cancelling"
        wait_until(
            lambda: alice.call("status", job_id=job_id)[0]["job"]["status"] == "cancelled",
            "the cancel the viewer asked for alice",
        )
    assert progress.senders and set(progress.senders) == {"coordinator"}
    assert steps_seen_by_viewer.senders == [], "the viewer may not read the solve's steps"
    assert set(steps.senders) == {"coordinator"}, "the viewer's forged steps reached a worker"


def test_a_stream_of_bad_handshakes_neither_stops_a_job_nor_locks_out_a_client(
    secure,
) -> None:
    """Zenoh pauses its TLS accept loop after each failed handshake (about 100 ms); a
    bounded stream of them must still leave room for a legitimate client (how long it
    takes to get in is measured by ``benchmarks/bench_security.py``)."""
    state, client = secure
    job_id = client.call("submit", config=job(name="flooded"))[0]["job_id"]
    stop, failures = threading.Event(), []

    def flood() -> None:
        bad = connect_config(state.endpoint.replace("tls/", "tcp/"), None)
        bad.insert_json5("connect/timeout_ms", "300")
        while not stop.is_set():
            try:
                zenoh.open(bad).close()
            except zenoh.ZError:
                failures.append(1)

    flooder = threading.Thread(target=flood, daemon=True)
    flooder.start()
    try:
        time.sleep(1.0)
        with session_as(state, "client") as late:
            assert Client(late, KEYS, timeout=10).coordinator_alive()
        wait_until(
            lambda: client.call("status", job_id=job_id)[0]["job"]["status"] == "done",
            "the job to finish during the flood",
        )
    finally:
        stop.set()
        flooder.join(timeout=10)
    assert failures, "the flood made handshakes that failed"


def test_secure_peers_link_directly_and_print_as_one_process(
    start_cluster: StartCluster,
) -> None:
    """Peer-mode workers accept each other's worker certificates and pass halos directly,
    under the same rules (no fallback to the router)."""
    with start_cluster("secpeers", worker_mode="peer") as peers:
        client = peers.client
        config = job(name="peers", part={"shape": "square", "layers": 3})
        job_id = client.call("submit", config=config)[0]["job_id"]
        wait_until(
            lambda: client.call("status", job_id=job_id)[0]["job"]["status"] == "done", "the job"
        )
        _, files = client.call("result", job_id=job_id)
    logs = "".join((peers.root / "logs" / f"worker-{i}.log").read_text() for i in (1, 2))
    assert "peer mode" in logs and "going through the router" not in logs
    expected = run_job(JobConfig.model_validate(config))["dmpc"]
    for record, layer in zip(expected.layers, layers_of(files, "dmpc"), strict=True):
        assert_same_maps(layer, record)
