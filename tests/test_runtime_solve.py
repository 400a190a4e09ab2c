"""The distributed solve over real worker processes equals the in-process DMPC.

A router and the coordinator's solver run in the test process; workers are spawned
interpreters. Worker failure is injected at a fixed iteration (not after a delay), so the
tests do not depend on timing.
"""

from __future__ import annotations

import itertools
import logging
import os
import queue
import signal
import subprocess
from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np
import pytest
from helpers import job_config, wait_until
from inkjet.config import JobConfig
from inkjet.model.halo import HALO_TOLERANCE
from inkjet.model.tiling import Tiling
from inkjet.mpc.dmpc import DistributedMPC
from inkjet.mpc.exchange import ExchangePlan
from inkjet.mpc.job_model import build_control_model
from inkjet.runtime.messages import Kind, StepBody
from inkjet.runtime.processes import free_port, spawn
from inkjet.runtime.session import SessionSettings, close, open_session
from inkjet.runtime.wire import Message, encode
from inkjet_coordinator.membership import Membership
from inkjet_coordinator.solver import DistributedSolver, Event
from inkjet_router.service import RouterSettings, open_router

pytestmark = pytest.mark.cluster
LEASE_MS = 1000
FLOAT32_AGREEMENT = 2e-6  # prices (of order 1) with float32 sweeps, cluster against one process
FLOAT32_HEIGHTS = 2e-8  # mm: the heights those prices print (docs/model.md, "float32 sweeps")
_jobs = itertools.count()


@pytest.fixture(scope="module")
def network(tmp_path_factory):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = open_router(RouterSettings(listen=[endpoint], lease_ms=LEASE_MS))
    settings = SessionSettings(connect=[endpoint], namespace="solvetest", lease_ms=LEASE_MS)
    session = open_session(settings, "test coordinator")
    events: queue.Queue[Event] = queue.Queue()
    membership = Membership(session, settings.keys, lambda change: events.put(change))
    yield settings, session, membership, events, tmp_path_factory.mktemp("logs")
    membership.close()
    close(session, "test coordinator")
    close(router, "test router")


@contextmanager
def workers(
    network, names: list[str], mode: str = "client", **extra: str
) -> Iterator[dict[str, subprocess.Popen]]:
    settings, _, membership, _, logs = network
    env = {
        "INKJET_CONNECT": settings.connect[0],
        "INKJET_NAMESPACE": settings.namespace,
        "INKJET_LEASE_MS": str(LEASE_MS),
        "INKJET_MODE": mode,
        **extra,
    }
    procs = {n: spawn("worker", {**env, "INKJET_WORKER_ID": n}, logs / f"{n}.log") for n in names}
    try:
        wait_until(lambda: set(names) <= set(membership.live()), f"workers {names}")
        yield procs
    finally:
        for proc in procs.values():
            if proc.poll() is None:
                os.kill(proc.pid, signal.SIGCONT)
                proc.terminate()
        for proc in procs.values():
            proc.wait(timeout=30)
        wait_until(lambda: not set(names) & set(membership.live()), "workers to leave")


@pytest.fixture(scope="module")
def pool(network):
    with workers(network, ["w0", "w1", "w2", "w3"]) as procs:
        yield procs


def job(px: int, py: int, nx: int = 12, ny: int = 12) -> JobConfig:
    return job_config(
        grid={"nx": nx, "ny": ny}, part={"shape": "square", "layers": 3},
        controller={"regions": [px, py], "horizon": 3, "tolerance": 1e-5},
    )  # fmt: skip


def solve_layers(network, config: JobConfig, use: list[str], events=None, layers: int = 2):
    """Distributed and in-process solutions of ``layers`` layers on the same measurements."""
    settings, session, membership, shared, _ = network
    model = build_control_model(config)
    solver = DistributedSolver(
        session,
        settings.keys,
        f"job{next(_jobs)}",
        config.model_dump(mode="json"),
        model,
        lambda: [w for w in membership.live() if w in use],
        events or shared,
        lambda: False,
        stall_seconds=60,
    )
    reference = DistributedMPC.from_model(model)
    rng = np.random.default_rng(7)
    results = []
    try:
        for layer in range(layers):
            measured = model.reference(layer) + rng.normal(0.0, 0.003, model.grid.n)
            inputs = model.layer_inputs(measured, layer)
            results.append((solver.solve(measured, layer), reference.solve(inputs)))
    finally:
        solver.close()
    return results


def assert_same(ours, theirs, atol: float = 10 * HALO_TOLERANCE) -> None:
    """The cluster's solve against one process's: within the halo's tolerance (the pattern
    in pL, so against the largest volume; docs/model.md)."""
    np.testing.assert_allclose(ours.u, theirs.u, rtol=0, atol=atol * 937.5)
    np.testing.assert_allclose(ours.prices, theirs.prices, rtol=0, atol=atol)


@pytest.mark.parametrize(
    ("count", "regions"),
    [(1, (2, 2)), (2, (2, 2)), (4, (2, 2)), (1, (3, 3)), (2, (3, 3)), (4, (3, 3))],
)
def test_workers_reproduce_in_process_dmpc(network, pool, count, regions) -> None:
    use = list(pool)[:count]
    for ours, theirs in solve_layers(network, job(*regions), use):
        assert ours.iterations == theirs.iterations and ours.converged == theirs.converged
        assert_same(ours, theirs)
        np.testing.assert_allclose(ours.residuals, theirs.residuals, rtol=1e-6)
        assert ours.restarts == 0


@pytest.mark.parametrize("dual_step", ["bb", "nonmonotone-bb", "nesterov"])
def test_every_dual_step_on_workers_reproduces_in_process_dmpc(network, pool, dual_step) -> None:
    """The other price steps (the default's is above) through the same messages: momentum
    and refusals travel in the step message, the rule's sums in the sums message."""
    config = job(3, 3).model_copy(deep=True)
    config.controller.dual_step = dual_step
    for ours, theirs in solve_layers(network, config, list(pool)[:2]):
        assert ours.iterations == theirs.iterations and ours.converged
        assert_same(ours, theirs)
        np.testing.assert_allclose(ours.price_changes, theirs.price_changes, rtol=1e-6)


def test_float32_sweeps_on_workers_reproduce_in_process_dmpc(network, pool) -> None:
    """Each worker's bands swept in float32 (``controller.sweep_precision``) against one
    process's whole grid in float32. A band's own nodes differ from the grid's by the
    halo's tolerance, far below float32's rounding, yet enough to round some of its terms
    the other way: the two agree to float32's precision, the printed heights within 2e-8
    mm (docs/model.md, "float32 sweeps"), not to float64's."""
    config = job(2, 4, nx=10, ny=120).model_copy(deep=True)
    config.controller.sweep_precision = "float32"
    model = build_control_model(config)
    differences = []
    for ours, theirs in solve_layers(network, config, list(pool)[:2]):
        assert ours.converged and abs(ours.iterations - theirs.iterations) <= 1
        heights = model.predict(np.zeros(model.grid.n), ours.u - theirs.u)  # ℬ Δu, mm
        differences.append(float(np.abs(heights).max()))
        np.testing.assert_allclose(ours.prices, theirs.prices, rtol=0, atol=FLOAT32_AGREEMENT)
    assert max(differences) <= FLOAT32_HEIGHTS
    assert max(differences) > 0.0  # float32's rounding did differ between the two


def test_workers_on_bands_of_a_tall_grid_reproduce_in_process_dmpc(network, pool) -> None:
    """Each share sees only its rows and the halo; the solve is the whole grid's."""
    config = job(2, 4, nx=10, ny=120)
    model = build_control_model(config)
    assert max(model.halo.y_minus, model.halo.y_plus) < 40, "the bands are narrower than the grid"
    for ours, theirs in solve_layers(network, config, list(pool)[:2], layers=1):
        assert ours.iterations == theirs.iterations
        assert_same(ours, theirs)


def test_workers_on_tiles_reproduce_in_process_dmpc(network, pool) -> None:
    """4 × 4 regions forced into 2 × 2 tiles (the picker's choice too), each smaller than
    the grid both ways: every worker sees its tile and the halo on all sides and reads its
    three neighbours, corners included; the solve is the whole grid's."""
    config = job(4, 4, nx=120, ny=120).model_copy(deep=True)
    config.controller.tiles = (2, 2)
    model = build_control_model(config)
    assert build_control_model(job(4, 4, nx=120, ny=120)).tiling(4) == Tiling(2, 2)
    plan = ExchangePlan.build(model.grid, model.regions, model.tiles(4), model.halo)
    for k, tile in enumerate(plan.tiles):
        assert tile.cols < model.grid.nx and tile.rows < model.grid.ny
        assert len({plan.share_of(p) for p in plan.sources(k)}) == 3
    for ours, theirs in solve_layers(network, config, list(pool), layers=1):
        assert ours.iterations == theirs.iterations
        assert_same(ours, theirs)


def test_a_worker_on_threads_beside_one_without_reproduces_in_process_dmpc(network) -> None:
    """One worker runs its share as two members on threads, its neighbour as one: the
    neighbour reads the team's exports as a share's, and the solve is the whole grid's."""
    config = job(4, 4, nx=120, ny=120).model_copy(deep=True)
    config.controller.tiles = (2, 1)
    logs = network[4]
    with (
        workers(network, ["t2"], INKJET_THREADS="2", INKJET_THREAD_NODES="1"),
        workers(network, ["t1"], INKJET_THREADS="1"),
    ):
        for ours, theirs in solve_layers(network, config, ["t1", "t2"], layers=2):
            assert ours.iterations == theirs.iterations
            assert_same(ours, theirs)
    assert "on 2 thread(s)" in (logs / "t2.log").read_text()
    assert "on 1 thread(s)" in (logs / "t1.log").read_text()


def test_peer_mode_workers_reproduce_in_process_dmpc(network) -> None:
    with workers(network, ["p0", "p1"], mode="peer"):
        for ours, theirs in solve_layers(network, job(2, 2), ["p0", "p1"]):
            assert_same(ours, theirs)


def test_peers_that_cannot_reach_each_other_fall_back_to_the_router(network, tmp_path) -> None:
    """Without gossip the peers never learn of each other, as behind firewalls: Zenoh's
    router does not pass halos between two peers, so one of them must go through it as a
    client (the router passes halos between a client and a peer: once the first has gone,
    the other may be reached before its own wait runs out)."""
    isolated = tmp_path / "no-gossip.json5"
    isolated.write_text("{ scouting: { gossip: { enabled: false } } }")
    logs = network[4]
    with workers(
        network,
        ["q0", "q1"],
        mode="peer",
        INKJET_ZENOH_CONFIG=str(isolated),
        INKJET_PEER_FALLBACK_SECONDS="2",
    ):
        (first, theirs), *rest = solve_layers(network, job(2, 2), ["q0", "q1"])
        assert first.restarts >= 1, "the first attempt cannot finish peer to peer"
        assert_same(first, theirs)
        for ours, theirs in rest:
            assert ours.restarts == 0
            assert_same(ours, theirs)
    fell_back = [
        "going through the router" in (logs / f"{n}.log").read_text() for n in ("q0", "q1")
    ]
    assert any(fell_back)


class FailAt(queue.Queue):
    """Delivers events, but first calls ``act(message)`` on the sums of iteration ``at``."""

    def __init__(self, at: int, layer: int, sender: str | None, act) -> None:
        super().__init__()
        self.at, self.layer, self.sender, self.act, self.done = at, layer, sender, act, False

    def put(self, item, block=True, timeout=None) -> None:
        if (
            not self.done
            and isinstance(item, Message)
            and item.kind is Kind.SUMS
            and item.iteration == self.at
            and item.layer == self.layer
            and self.sender in (None, item.sender)
        ):
            self.done = True
            self.act(item)
        super().put(item, block, timeout)


def test_bad_messages_injected_mid_solve_are_dropped_and_change_nothing(
    network, pool, caplog
) -> None:
    """Before any step 2 exists: garbage, wrong sizes, foreign, late, far-ahead, duplicate."""
    caplog.set_level(logging.WARNING)
    settings, session, membership, shared, logs = network
    keys = settings.keys

    def inject(sums: Message) -> None:
        job_id, attempt = sums.job, sums.attempt
        price = keys.layer_key(Kind.GRADIENT, job_id, 0, 0)
        step = keys.layer_key(Kind.STEP, job_id, 0)

        def put(key: str, message: Message) -> None:
            session.put(key, encode(message))

        session.put(price, b"not a frame")
        for wrong_size_or_foreign in (job_id, "other"):
            put(
                price,
                Message(
                    Kind.GRADIENT,
                    job=wrong_size_or_foreign,
                    layer=0,
                    attempt=attempt,
                    iteration=3,
                    region=0,
                    sender="intruder",
                    arrays={"values": np.zeros(3)},
                ),
            )
        for late_or_ahead in ((attempt - 1, 2), (attempt, 9)):
            put(
                step,
                Message(
                    Kind.STEP,
                    job=job_id,
                    layer=0,
                    attempt=late_or_ahead[0],
                    iteration=late_or_ahead[1],
                    sender="intruder",
                    body=StepBody(gamma=1e9, stop=True),
                ),
            )
        put(keys.layer_key(Kind.SUMS, job_id, 0, sums.region), sums)  # a duplicate

    events = FailAt(2, 0, None, inject)
    membership.notify = events.put
    try:
        rows = solve_layers(network, job(2, 2), ["w0", "w1"], events, layers=1)
    finally:
        membership.notify = shared.put
    assert events.done
    for ours, theirs in rows:
        assert_same(ours, theirs)
        assert ours.restarts == 0
    assert "duplicate" in caplog.text
    worker_logs = (logs / "w0.log").read_text() + (logs / "w1.log").read_text()
    for reason in (
        "bad magic",
        "values of shape (3,)",
        "does not match key",
        "late: from",
        "too far ahead",
    ):
        assert reason in worker_logs, reason


def failing_run(network, names, act_on, victim: str):
    membership = network[2]
    with workers(network, names) as procs:
        events = FailAt(3, 1, victim, lambda _: act_on(procs[victim]))
        membership.notify = events.put
        try:
            results = solve_layers(network, job(3, 3), names, events, layers=3)
        finally:
            membership.notify = network[3].put
        assert events.done
        return results, procs


def check_after_failure(results) -> None:
    for layer, (ours, theirs) in enumerate(results):
        assert_same(ours, theirs)
        assert ours.restarts == (1 if layer == 1 else 0)


def test_a_killed_worker_mid_solve_is_replaced_and_the_layer_still_matches(network) -> None:
    def kill(proc: subprocess.Popen) -> None:
        proc.kill()
        proc.wait()

    results, _ = failing_run(network, ["k0", "k1", "k2"], kill, "k1")
    check_after_failure(results)


def test_a_hung_worker_is_dropped_after_its_lease(network) -> None:
    results, _ = failing_run(
        network, ["h0", "h1"], lambda proc: os.kill(proc.pid, signal.SIGSTOP), "h0"
    )
    check_after_failure(results)


def test_a_passed_layer_deadline_stops_the_distributed_solve(network, pool) -> None:
    config = job(2, 2).model_copy(deep=True)
    config.controller.max_seconds = 1e-6
    (ours, _), *_ = solve_layers(network, config, list(pool)[:2], layers=1)
    assert ours.iterations == 1 and not ours.converged
    qp = build_control_model(config).qp
    assert np.all((ours.u >= qp.v_min) & (ours.u <= qp.v_max))
