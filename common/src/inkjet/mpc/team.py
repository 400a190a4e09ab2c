"""One share on several threads: its regions split into members that act as that one share.

A process that holds a share (a region worker, or ``inkjet print``) splits its regions into
up to ``threads`` members of whole regions, each with its own tile and sweeps, and runs
their :class:`~inkjet.mpc.algorithm.ShareRun` side by side on threads (the kernels release
the GIL). To everyone else the team is the share it splits: it sends the share's gradient
exports, one sums message with a row per region and one final message, so neither the
protocol nor the coordinator knows how many threads a worker has. The members exchange
their halos in memory.

Every member moves its tile's prices by the same arithmetic on the same values as the
share would (:mod:`inkjet.mpc.iterates`), so a team differs from its share only where a
member's tile cuts a halo: by less than the halo tolerance (docs/model.md).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from inkjet.model.grid import Grid
from inkjet.model.regions import Region
from inkjet.model.tiles import Halo, Tile
from inkjet.model.tiling import RegionGrid, deal, pick_tiling
from inkjet.mpc.algorithm import Phase, ShareLink, ShareRun, advance_all
from inkjet.mpc.exchange import ExchangePlan, Placement, ShareExchange, lead, take_rows
from inkjet.mpc.price_step import Step
from inkjet.mpc.share import Share

MIN_MEMBER_NODES = 100_000
"""The fewest own nodes a member gets. Two members on two cores took 1.2× less time per
iteration than one at 450² (about this many nodes each), 1.35× at 1000², as long at 300²
and 1.6× longer at 100²: the members' Python (their drivers, the kernels' calls) takes
turns on the GIL, a round costs two hand-offs to the threads, and two members share the
memory bandwidth (``benchmarks/bench_threads.py``, docs/benchmarks.md)."""


MakeShare = Callable[[list[Region], Tile], Share]
"""Builds a member's share: its regions and the tile its operator covers."""

OnTile = Callable[[Tile], tuple[np.ndarray, np.ndarray]]
"""r_0 … r_N and ū of the layer on a tile (mm, pL): what a member's run reads."""


def members_of(
    grid: Grid,
    regions: list[Region],
    share: Sequence[int],
    halo: Halo,
    threads: int,
    min_nodes: int = MIN_MEMBER_NODES,
) -> list[list[int]]:
    """The share's regions in up to ``threads`` members, each a rectangle of whole regions
    where the share is one: the tiling whose largest member with its halo is smallest.

    No member gets fewer than ``min_nodes`` own nodes unless the share has fewer; a share
    that is not a rectangle (several tiles dealt to one worker) is split into runs of
    regions.
    """
    share = sorted(share)
    nodes = sum(regions[j].nodes.size for j in share)
    count = max(1, min(threads, len(share), nodes // max(1, min_nodes)))
    if count == 1:
        return [share]
    columns = sorted({regions[j].x_range for j in share})
    rows = sorted({regions[j].y_range for j in share})
    if len(columns) * len(rows) != len(share):
        return deal([[j] for j in share], count)
    at = {(regions[j].x_range, regions[j].y_range): j for j in share}
    block = RegionGrid(columns, rows, grid)
    tiling = pick_tiling(block, count, halo)
    return [
        sorted(at[(columns[k % len(columns)], rows[k // len(columns)])] for k in tile)
        for tile in block.tiles(tiling)
    ]


@dataclass(frozen=True)
class Member:
    """One thread's part of a team: a share of some of the team's regions.

    ``outward``: for each of its regions that shares outside the team read, the rows of the
    team's export (what those shares expect) within the member's export (which also holds
    the nodes its sibling members read); None where the two are the same. ``inward``: its
    regions whose exports a sibling reads, kept in memory.
    """

    share: Share
    exchange: ShareExchange
    outward: dict[int, np.ndarray | None]
    inward: frozenset[int]
    rows: np.ndarray  # the member's regions' rows among the team's regions
    nodes: np.ndarray  # the member's own nodes' rows among the team's

    @property
    def key(self) -> tuple[tuple[int, ...], Tile]:
        """What the member's share is built from: its regions and its tile."""
        return tuple(r.index for r in self.share.regions), self.share.tile


class Team:
    """A share held by one process, run as members on threads (one member: the share itself).

    ``plan`` is the assignment's exchange plan and ``index`` the team's share in it;
    ``threads`` and ``min_nodes`` bound the members as :func:`members_of` does. What a member
    sends and reads depends on the whole plan, so a new assignment makes a new team; its
    members' shares (their sweeps, most of the set-up) are taken from ``reuse``, the team of
    the last assignment, where a member holds the same regions on the same tile.
    """

    def __init__(
        self,
        grid: Grid,
        plan: ExchangePlan,
        index: int,
        halo: Halo,
        threads: int,
        make_share: MakeShare,
        min_nodes: int = MIN_MEMBER_NODES,
        reuse: Team | None = None,
    ) -> None:
        held = plan.shares[index]
        groups = members_of(grid, plan.regions, held, halo, threads, min_nodes)
        self.regions, self.lead = held, lead(held)
        self.held = frozenset(held)
        if len(groups) == 1:
            inner, at = plan, [index]
        else:
            others = [s for k, s in enumerate(plan.shares) if k != index]
            inner = ExchangePlan.build(grid, plan.regions, others + groups, halo)
            at = [inner.shares.index(group) for group in groups]
        built: dict[tuple[tuple[int, ...], Tile], Share] = {}
        if reuse is not None:
            built = {member.key: member.share for member in reuse.members}
        shares = [
            built.get((tuple(inner.shares[k]), inner.tiles[k]))
            or make_share([plan.regions[j] for j in inner.shares[k]], inner.tiles[k])
            for k in at
        ]
        self.nodes = np.sort(np.concatenate([share.nodes for share in shares]))
        self.members: list[Member] = [
            self._member(plan, inner, k, share, set(at) - {k})
            for k, share in zip(at, shares, strict=True)
        ]
        self._pool = ThreadPoolExecutor(len(self.members)) if len(self.members) > 1 else None

    def _member(
        self, plan: ExchangePlan, inner: ExchangePlan, k: int, share: Share, siblings: set[int]
    ) -> Member:
        """Member ``k`` of ``inner`` (its ``siblings`` the team's other members there): its
        sources outside the team send the team's exports."""
        view = inner.view(k, share.nodes)
        imports = {
            p: place if p in self.held else Placement.of(share.tile, plan.exports[p])
            for p, place in view.imports.items()
        }
        outward: dict[int, np.ndarray | None] = {}
        for j in inner.shares[k]:
            if plan.readers[j]:
                rows = np.searchsorted(inner.exports[j], plan.exports[j])
                outward[j] = None if rows.size == inner.exports[j].size else rows
        regions = np.searchsorted(self.regions, inner.shares[k])
        inward = frozenset(j for j in inner.shares[k] if inner.readers[j] & siblings)
        return Member(
            share,
            ShareExchange(view.sources, view.starts, imports, view.exports),
            outward,
            inward,
            regions,
            np.searchsorted(self.nodes, share.nodes),
        )

    @property
    def threads(self) -> int:
        return len(self.members)

    def lipschitz_factors(self) -> tuple[float, float, float]:
        """The share's (max column 1-norm, max row 1-norm of F, min of H) over its members."""
        factors = [member.share.lipschitz_factors() for member in self.members]
        col, row, h = zip(*factors, strict=True)
        return max(col), max(row), min(h)

    def map(self, work: Callable[[int], bool]) -> list[bool]:
        """``work`` on every member's index, side by side on the team's threads."""
        if self._pool is None:
            return [work(k) for k in range(len(self.members))]
        return list(self._pool.map(work, range(len(self.members))))

    def close(self) -> None:
        """Let the threads go (a worker releasing the job)."""
        if self._pool is not None:
            self._pool.shutdown(wait=False)


class TeamRun:
    """The team's side of one solve: a :class:`ShareRun` per member, advanced side by side.

    It has a ShareRun's face (``advance``, ``phase``, ``iteration``, ``done``) and sends
    what the team's share would, in its order: the members' sums and finals are gathered
    into one of each, their exports go out as the share's after the sums, and what one
    member exports to another stays in memory.
    """

    def __init__(self, team: Team, on_tile: OnTile) -> None:
        self.team = team
        self.runs = [
            ShareRun(member.share, member.exchange, *on_tile(member.share.tile))
            for member in team.members
        ]
        # what the members sent, kept in memory: exports by (region, iteration), sums by
        # iteration and member, finals (u_0, λ) by member
        self.halos: dict[tuple[int, int], np.ndarray] = {}
        self.sums: dict[int, dict[int, np.ndarray]] = {}
        self.finals: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        # the members' exports to other shares, sent after the team's sums (region, s, values)
        self.outgoing: list[tuple[int, int, np.ndarray]] = []

    @property
    def phase(self) -> Phase:
        """The phase of the member furthest behind: what the team waits for."""
        order = list(Phase)
        return min((run.phase for run in self.runs), key=order.index)

    @property
    def iteration(self) -> int:
        return min(run.iteration for run in self.runs)

    @property
    def done(self) -> bool:
        return all(run.done for run in self.runs)

    def advance(self, link: ShareLink) -> bool:
        """Every member as far as its messages allow, then the team's sums or final out."""

        def drive(k: int) -> bool:
            return advance_all(self.runs[k], MemberLink(self, k, link))

        moved = any(self.team.map(drive))
        self._gather(link)
        for region, iteration, values in self.outgoing:
            link.send_gradient(region, iteration, values)
        self.outgoing = []
        if self.halos:
            floor = self.iteration
            self.halos = {slot: v for slot, v in self.halos.items() if slot[1] >= floor}
        return moved

    def _gather(self, link: ShareLink) -> None:
        """Send the team's sums once every member's are in, and its final values."""
        members = self.team.members
        for s in sorted(self.sums):
            parts = self.sums[s]
            if len(parts) < len(members):
                continue
            first = next(iter(parts.values()))
            sums = np.empty((len(self.team.regions), first.shape[1]))
            for k, member in enumerate(members):
                sums[member.rows] = parts[k]
            link.send_sums(self.team.lead, s, sums)
            del self.sums[s]
        if len(self.finals) == len(members):
            n, big_n = self.team.nodes.size, members[0].share.qp.horizon
            u0, prices = np.empty(n), np.empty((n, big_n))
            for k, member in enumerate(members):
                u0[member.nodes], prices[member.nodes] = self.finals[k]
            link.send_final(self.team.lead, self.iteration, u0, prices)
            self.finals = {}


class MemberLink:
    """A member's link: the team's messages through the process's link, siblings in memory."""

    def __init__(self, run: TeamRun, index: int, link: ShareLink) -> None:
        self.run, self.index, self.link = run, index, link
        self.member = run.team.members[index]

    def start(self, region: int) -> tuple[np.ndarray, np.ndarray] | None:
        return self.link.start(region)

    def gradient(self, region: int, iteration: int) -> np.ndarray | None:
        if region in self.run.team.held:
            return self.run.halos.get((region, iteration))
        return self.link.gradient(region, iteration)

    def step(self, iteration: int) -> tuple[Step, bool] | None:
        return self.link.step(iteration)

    def send_gradient(self, region: int, iteration: int, values: np.ndarray) -> None:
        if region in self.member.inward:
            self.run.halos[(region, iteration)] = values
        if region in self.member.outward:
            rows = self.member.outward[region]
            self.run.outgoing.append(
                (region, iteration, values if rows is None else take_rows(values, rows))
            )

    def send_sums(self, lead: int, iteration: int, sums: np.ndarray) -> None:
        self.run.sums.setdefault(iteration, {})[self.index] = sums

    def send_final(self, lead: int, iteration: int, u0: np.ndarray, prices: np.ndarray) -> None:
        self.run.finals[self.index] = (u0, prices)
