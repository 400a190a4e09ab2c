"""Partitions survived: hosts' links cut at the kernel while a job runs (``tests/netns.py``).

Router, coordinator, plant-sim and two workers run on hosts of their own. A worker's or the
coordinator's link is cut mid-job — its switch port down, or iptables DROP both ways or one
way — for longer than the lease, then healed; a link also flaps. Each time the job
finishes with the in-process print's heights, the cut host's part is seen lost (the
coordinator's log, and for a worker a new assignment without it) while the job still ran,
and the cut worker is back afterwards. Stale messages of an earlier epoch, recorded and
replayed into a later one, are dropped and change nothing. Each test prints how long the
cut took to be noticed and the regions to be reassigned.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from functools import cache

import pytest
import zenoh
from helpers import SMALL_JOB, assert_same_maps, job_document, layers_of, wait_until
from inkjet.config import JobConfig
from inkjet.printing.closed_loop import PrintRun, run_job
from inkjet.runtime.keys import decode_job_sample
from inkjet.runtime.messages import Kind
from inkjet.runtime.session import SessionSettings, close, open_session, publish
from inkjet.runtime.wire import Message
from inkjet_coordinator.service import CoordinatorSettings
from inkjet_region_worker.service import WorkerSettings
from netns import (
    CUTS,
    Cut,
    Hosts,
    NetnsCluster,
    first,
    namespaces,
    netns_cluster,
    unavailable,
)

UNAVAILABLE = unavailable()
pytestmark = [
    pytest.mark.netns,
    pytest.mark.skipif(UNAVAILABLE is not None, reason=UNAVAILABLE or ""),
]

LEASE_MS = 1000
CUT_SECONDS = 3 * LEASE_MS / 1000  # longer than the lease: the far side gives the link up
FLAP_LAYERS = 1000  # outlasts 5 flaps (20 s) where a layer takes 0.03 s (the fastest machine seen)
REPLAY_LAYERS = 400  # outlasts a cut, a rejoin and two replays at 0.015 s a layer
VICTIM = "worker-1"


@pytest.fixture(scope="module")
def hosts(tmp_path_factory: pytest.TempPathFactory) -> Iterator[NetnsCluster]:
    reference(30)  # the in-process prints first: they also compile the sweeps' cache
    reference(FLAP_LAYERS)
    reference(REPLAY_LAYERS)
    with netns_cluster(tmp_path_factory.mktemp("netns"), workers=2, lease_ms=LEASE_MS) as c:
        yield c


def job(layers: int) -> dict:
    """A small DMPC job of ``layers`` layers, 0.1–0.3 s each on this cluster."""
    return job_document(SMALL_JOB, name="hosts", part={"layers": layers}, compare_open_loop=False)


@cache
def reference(layers: int) -> PrintRun:
    return run_job(JobConfig.model_validate(job(layers)))["dmpc"]


def status(c: NetnsCluster, job_id: str) -> tuple[str, int]:
    data = c.client.call("status", job_id=job_id)[0]
    return data["job"]["status"], data["layers_done"]["dmpc"]


def under_way(c: NetnsCluster, layers: int) -> str:
    """Submit the job once every worker holds regions, and return when 2 layers are done."""
    wait_until(lambda: len(c.live_workers()) == len(c.workers), "every worker to be live")
    job_id = c.client.call("submit", config=job(layers))[0]["job_id"]
    wait_until(lambda: status(c, job_id)[1] >= 2, f"job {job_id} under way")
    holders = {w for w, regions in c.live_workers().items() if regions}
    assert holders == set(c.workers), f"not every worker holds regions: {holders}"
    return job_id


def finished_as_in_process(c: NetnsCluster, job_id: str, layers: int) -> None:
    wait_until(lambda: status(c, job_id)[0] != "running", f"job {job_id} to end", 240, 0.5)
    assert status(c, job_id)[0] == "done", c.log("coordinator")[-3000:]
    files = c.client.call("result", job_id=job_id)[1]
    stored = layers_of(files, "dmpc")
    assert len(stored) == layers
    for record, layer in zip(reference(layers).layers, stored, strict=True):
        assert_same_maps(layer, record)


def reassigned_without(c: NetnsCluster, worker: str, since: float) -> tuple[float, float]:
    """Wait until the coordinator saw ``worker`` go and gave its regions to the others."""
    return wait_until(
        lambda: c.reassigned_without(worker, since),
        f"the coordinator to reassign {worker}'s regions",
        60,
    )


def report(what: str, noticed: float, reassigned: float | None = None) -> None:
    tail = f", regions reassigned after {reassigned:.2f} s" if reassigned is not None else ""
    print(f"\n{what}: noticed after {noticed:.2f} s{tail} (lease {LEASE_MS / 1000:g} s)")


# -- the tests --------------------------------------------------------------------------------


@pytest.mark.parametrize("how", CUTS)
def test_a_worker_cut_off_mid_job_is_replaced_and_rejoins(hosts: NetnsCluster, how: Cut) -> None:
    layers = 30
    job_id = under_way(hosts, layers)
    cut_at = time.time()
    hosts.hosts.cut(VICTIM, how)
    try:
        assert status(hosts, job_id)[1] < layers, "the job ended before the cut"
        noticed, reassigned = reassigned_without(hosts, VICTIM, cut_at)
        assert status(hosts, job_id)[1] < layers, "the job ended before the cut was noticed"
        time.sleep(max(0.0, cut_at + CUT_SECONDS - time.time()))
    finally:
        hosts.hosts.heal(VICTIM)
    report(f"{VICTIM} cut ({how})", noticed, reassigned)
    finished_as_in_process(hosts, job_id, layers)
    wait_until(lambda: VICTIM in hosts.live_workers(), f"{VICTIM} to rejoin", 60)
    assert "DROP" not in hosts.hosts.rules(VICTIM)


@pytest.mark.parametrize("how", CUTS)
def test_the_coordinator_cut_off_mid_job_resumes_it(hosts: NetnsCluster, how: Cut) -> None:
    layers = 30
    job_id = under_way(hosts, layers)
    cut_at = time.time()
    hosts.hosts.cut("coordinator", how)
    try:
        lost = wait_until(
            lambda: first(hosts.lines_since("coordinator", cut_at), r"worker \S+ is gone"),
            "the coordinator to lose its workers",
            60,
        )
        time.sleep(max(0.0, cut_at + CUT_SECONDS - time.time()))
    finally:
        hosts.hosts.heal("coordinator")
    report(f"coordinator cut ({how})", lost[0] - cut_at)
    wait_until(hosts.client.coordinator_alive, "the coordinator to be back", 60)
    layers_done = status(hosts, job_id)[1]
    assert layers_done < layers, "the job ended before the cut was healed"
    finished_as_in_process(hosts, job_id, layers)
    healed = hosts.lines_since("coordinator", cut_at)
    assert first(healed, rf"job {job_id} epoch \d+: regions"), "no new assignment after healing"
    wait_until(lambda: len(hosts.live_workers()) == 2, "both workers seen again", 60)


def test_a_worker_whose_link_flaps_is_replaced_each_time(hosts: NetnsCluster) -> None:
    layers = FLAP_LAYERS
    job_id = under_way(hosts, layers)
    began = time.time()
    for flap in range(5):
        hosts.hosts.cut(VICTIM, "link")
        time.sleep(2.0)
        try:
            assert status(hosts, job_id)[1] < layers, f"the job ended during flap {flap + 1}"
        finally:
            hosts.hosts.heal(VICTIM)
        time.sleep(2.0)
    lines = hosts.lines_since("coordinator", began)
    losses = sum(1 for _, text in lines if f"worker {VICTIM} is gone" in text)
    print(f"\n{VICTIM} flapped 5 times (down 2 s, up 2 s): lost {losses} times")
    assert losses >= 1, "the coordinator never noticed the flapping link"
    finished_as_in_process(hosts, job_id, layers)
    wait_until(lambda: VICTIM in hosts.live_workers(), f"{VICTIM} to rejoin", 60)


class Recorder:
    """Every solve message of one job, as it passed, from sessions with each role's
    certificate (a worker's reads starts, steps and gradients, the coordinator's the rest)."""

    def __init__(self, c: NetnsCluster) -> None:
        self.c = c
        self.messages: list[tuple[str, Message]] = []
        self._lock = threading.Lock()
        keys = c.client.keys
        self.sessions = {
            "worker": self._open(WorkerSettings, worker_id="replayer"),
            "coordinator": self._open(CoordinatorSettings),
        }
        reads = {
            "worker": (Kind.START, Kind.STEP, Kind.GRADIENT),
            "coordinator": (Kind.SUMS, Kind.FINAL),
        }
        self.subscribers = [
            self.sessions[role].declare_subscriber(keys.layer_key(kind, "*"), self._keep)
            for role, kinds in reads.items()
            for kind in kinds
        ]
        self.subscribers.append(
            self.sessions["coordinator"].declare_subscriber(keys.ready("*"), self._keep)
        )

    def _open(self, kind: type[SessionSettings], **fields: str) -> zenoh.Session:
        own = self.c.settings
        settings = kind(
            connect=own.connect,
            namespace=own.namespace,
            certs=own.certs,
            shared_memory=False,
            **fields,
        )
        return open_session(settings, f"recorder ({kind.certificate_role})")

    def _keep(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        message = decode_job_sample(self.c.client.keys, key, sample.payload.to_bytes())
        with self._lock:
            self.messages.append((key, message))

    def of(self, job: str) -> list[tuple[str, Message]]:
        """The messages of ``job`` recorded so far, in the order they came."""
        with self._lock:
            return [(key, message) for key, message in self.messages if message.job == job]

    def replay(self, messages: list[tuple[str, Message]]) -> None:
        """Publish ``messages`` again, each with the certificate of the role that sent it."""
        for key, message in messages:
            role = "coordinator" if message.sender == "coordinator" else "worker"
            publish(self.sessions[role], key, message)

    def close(self) -> None:
        for subscriber in self.subscribers:
            subscriber.undeclare()
        for role, session in self.sessions.items():
            close(session, f"recorder ({role})")


def test_messages_of_an_earlier_epoch_replayed_into_a_later_one_change_nothing(
    hosts: NetnsCluster,
) -> None:
    layers = REPLAY_LAYERS
    wait_until(lambda: len(hosts.live_workers()) == 2, "both workers")
    recorder = Recorder(hosts)
    try:
        time.sleep(1.0)  # the recorder's subscriptions reach the router (checked below)
        job_id = hosts.client.call("submit", config=job(layers))[0]["job_id"]
        wait_until(lambda: status(hosts, job_id)[1] >= 2, f"job {job_id} under way")
        first_epoch = recorder.of(job_id)
        assert any(m.sender == VICTIM for _, m in first_epoch), "nothing of the victim recorded"
        cut_at = time.time()
        hosts.hosts.cut(VICTIM, "link")
        try:
            reassigned_without(hosts, VICTIM, cut_at)
            replayed_at = time.time()
            recorder.replay(first_epoch)  # into the epoch without the victim
            time.sleep(max(0.0, cut_at + CUT_SECONDS - time.time()))
        finally:
            hosts.hosts.heal(VICTIM)
        assert status(hosts, job_id)[1] < layers, "the job ended before the replay"
        stale = recorder.of(job_id)  # the epoch without the victim too: its ready is in
        wait_until(lambda: hosts.live_workers().get(VICTIM), f"{VICTIM} to hold regions again")
        recorder.replay(stale)  # and all of it into the epoch the victim rejoined in
        assert status(hosts, job_id)[1] < layers, "the job ended before the second replay"
        finished_as_in_process(hosts, job_id, layers)
    finally:
        recorder.close()
    kinds = {m.kind for _, m in stale}
    assert kinds >= {Kind.START, Kind.STEP, Kind.GRADIENT, Kind.SUMS, Kind.FINAL, Kind.READY}
    dropped = [
        text
        for name in [*hosts.workers, "coordinator"]
        for _, text in hosts.lines_since(name, replayed_at)
        if text.startswith("dropped")
    ]
    print(
        f"\nreplayed {len(first_epoch)} messages of the first epoch into the second, then "
        f"{len(stale)} of both into the third: {len(dropped)} drops logged"
    )
    for kind in kinds:
        assert any(text.startswith(f"dropped {kind}") for text in dropped), kind


def test_hosts_are_removed_even_when_the_code_using_them_fails() -> None:
    with pytest.raises(RuntimeError, match="boom"), Hosts() as made:
        made.add("a")
        made.add("b")
        made.cut("a", "drop-both")
        made.cut("b", "link")
        assert "DROP" in made.rules("a")
        raise RuntimeError("boom")
    assert not [n for n in namespaces() if n.startswith(f"{made.run}-")]
