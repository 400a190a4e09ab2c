"""A share on several threads (inkjet.mpc.team): its members act as the one share.

The members split the share's regions, each with its own tile, and swap their halos in
memory; to the other shares and the coordinator the team sends what the share would. So a
team's solve is the share's to within the halo's tolerance, whatever the split, and its
messages have the share's slots and shapes, which is what lets a worker on threads sit
beside workers without.
"""

from __future__ import annotations

from functools import partial

import numpy as np
import pytest
from inkjet.model.grid import Grid
from inkjet.model.halo import HALO_TOLERANCE, measure_halos
from inkjet.model.regions import partition
from inkjet.model.tiling import RegionGrid, Tiling
from inkjet.mpc.dmpc import DistributedMPC
from inkjet.mpc.exchange import ExchangePlan
from inkjet.mpc.links import MemoryTransport, unpack
from inkjet.mpc.problem import LayerInputs, LayerQP, Weights
from inkjet.mpc.settings import DMPCSettings
from inkjet.mpc.share import Share
from inkjet.mpc.team import Team, members_of
from inkjet.resources import available_cores
from inkjet.runtime.lifecycle import run_service
from inkjet.runtime.messages import Kind
from inkjet.runtime.wire import Message
from inkjet_region_worker.service import WorkerSettings
from test_mpc import LAYER, V0, operator

GRID, HORIZON = Grid(150, 140), 3


def layer() -> tuple[LayerQP, LayerInputs]:
    qp = LayerQP(HORIZON, Weights(), 0.0, 2 * V0, V0, LAYER)
    rng = np.random.default_rng(5)
    h = LAYER * (2 + 0.3 * rng.standard_normal(GRID.n))
    references = LAYER * (2 + np.arange(HORIZON + 1))[:, None] * np.ones((1, GRID.n))
    return qp, LayerInputs(h, references, np.full((HORIZON, GRID.n), V0))


def dmpc(shares: list[list[int]] | None, threads: int, wire: bool = False) -> DistributedMPC:
    qp, _ = layer()
    halo = measure_halos(operator, GRID).union
    return DistributedMPC(
        qp, GRID, partition(GRID, 6, 6), partial(operator, GRID), halo, DMPCSettings(1e-6),
        shares, wire, threads, thread_nodes=1,
    )  # fmt: skip


TILES = RegionGrid.of(GRID, 6, 6).tiles(Tiling(3, 3))


def test_members_are_rectangles_of_whole_regions_that_cover_the_share() -> None:
    regions = partition(GRID, 6, 6)
    halo = measure_halos(operator, GRID).union
    share = TILES[4]  # 2 × 2 regions in the middle
    for threads in (2, 3, 4):
        members = members_of(GRID, regions, share, halo, threads, min_nodes=1)
        assert sorted(r for m in members for r in m) == sorted(share)
        assert 1 < len(members) <= threads
        for member in members:
            columns = {regions[j].x_range for j in member}
            rows = {regions[j].y_range for j in member}
            assert len(columns) * len(rows) == len(member)  # a rectangle
    assert len(members_of(GRID, regions, share, halo, 4, min_nodes=1)) == 4
    # a share of fewer nodes than two members' minimum stays whole
    nodes = sum(regions[j].nodes.size for j in share)
    assert members_of(GRID, regions, share, halo, 4, min_nodes=nodes // 2 + 1) == [share]
    # regions that are no rectangle (tiles dealt to one worker) go in runs
    odd = [*TILES[0], *TILES[1], TILES[2][0]]
    runs = members_of(GRID, regions, odd, halo, 2, min_nodes=1)
    assert len(runs) == 2 and sorted(r for m in runs for r in m) == sorted(odd)


@pytest.mark.parametrize(("shares", "threads"), [(None, 2), (None, 4), (TILES, 2), (TILES, 3)])
def test_a_team_solves_as_its_share_does(shares, threads) -> None:
    """The whole grid on 2 or 4 threads, and each of 3 × 3 tiles on 2 or 3 (whose members
    read their siblings in memory and the other tiles' exports): the one share's solve to
    within the halo's tolerance, in as many iterations."""
    _, inputs = layer()
    expected = dmpc(None, 1).solve(inputs)
    teamed = dmpc(shares, threads)
    assert all(len(team.members) > 1 for team in teamed.teams)
    result = teamed.solve(inputs)
    assert result.iterations == expected.iterations
    np.testing.assert_allclose(result.x, expected.x, rtol=0, atol=10 * HALO_TOLERANCE)
    np.testing.assert_allclose(result.prices, expected.prices, rtol=0, atol=10 * HALO_TOLERANCE)


class Recording(MemoryTransport):
    """The in-memory transport, with every message posted kept."""

    def __init__(self) -> None:
        super().__init__(wire=True)
        self.posted: list[Message] = []

    def post(self, message: Message) -> None:
        self.posted.append(message)
        super().post(message)


def test_a_team_sends_what_its_share_would(monkeypatch) -> None:
    """Per iteration one sums message per share with a row per region, and each region's
    exports at the size the plan gives the other shares: the same slots and shapes as the
    one-thread solve's, through the wire format."""
    _, inputs = layer()
    sent: dict[int, list[Message]] = {}
    for threads in (1, 2):
        recording = Recording()
        monkeypatch.setattr("inkjet.mpc.dmpc.MemoryTransport", lambda wire, r=recording: r)
        teamed = dmpc(TILES, threads, wire=True)
        teamed.solve(inputs)
        sent[threads] = recording.posted
    plan: ExchangePlan = teamed.plan

    def slots(messages: list[Message]) -> list[tuple]:
        return sorted(
            (m.kind.value, m.region, m.iteration, tuple(a.shape for a in unpack(m)))
            for m in messages
        )

    assert slots(sent[2]) == slots(sent[1])
    for message in sent[2]:
        if message.kind is Kind.GRADIENT:
            (values,) = unpack(message)
            assert values.shape[0] == plan.exports[message.region].size
        if message.kind is Kind.SUMS:
            share = plan.shares[plan.share_of(message.region)]
            assert message.region == min(share)
            (sums,) = unpack(message)
            assert sums.shape[0] == len(share)


def test_a_worker_refuses_more_threads_than_its_cores(caplog: pytest.LogCaptureFixture) -> None:
    cores = available_cores()
    argv = ["--threads", str(cores + 1)]
    with pytest.raises(SystemExit) as exited:
        run_service("inkjet-region-worker", WorkerSettings, lambda *_: None, argv)
    assert exited.value.code == 2
    assert caplog.messages == [
        f"inkjet-region-worker: bad settings: threads: {cores + 1} threads is more than the "
        f"{cores} cores this worker has"
    ]
    assert WorkerSettings(threads=cores).threads == cores


def test_a_new_assignment_replans_the_team_and_keeps_its_sweeps() -> None:
    """The same regions under a plan whose other shares changed: the members' shares (their
    sweeps) are kept, and what they export outward is the new plan's — here all their nodes,
    as a share of two tiles around the corner now holds them in its rectangle."""
    regions = partition(GRID, 6, 6)
    halo = measure_halos(operator, GRID).union
    qp, _ = layer()
    built: list[tuple[int, ...]] = []

    def make_share(held, tile):
        built.append(tuple(r.index for r in held))
        return Share(qp, held, partial(operator, GRID)(tile))

    before = ExchangePlan.build(GRID, regions, TILES, halo)
    corner = sorted(TILES[5] + TILES[7])
    after = ExchangePlan.build(GRID, regions, [*TILES[:5], TILES[6], corner, TILES[8]], halo)
    mine = TILES[8]
    first = Team(GRID, before, before.shares.index(mine), halo, 2, make_share, 1)
    count = len(built)
    second = Team(GRID, after, after.shares.index(mine), halo, 2, make_share, 1, reuse=first)
    assert len(built) == count == len(first.members) == 2, "no share built again"
    changed = False
    for member in second.members:
        for j, rows in member.outward.items():
            inner = member.share.nodes[member.exchange.exports[j]]
            sent = inner if rows is None else inner[rows]
            np.testing.assert_array_equal(sent, after.exports[j])
            changed |= not np.array_equal(after.exports[j], before.exports[j])
    assert changed, "the new plan's exports differ from the old one's"
