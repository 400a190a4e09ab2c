"""Which nodes each region sends its neighbours, and where each receiver puts them.

Every share (a set of regions, held by one process) has an operator that covers the
share's tile: its regions' bounding rectangle widened by the halo on every side
(:func:`share_tile`). Per iteration, region p publishes its gradient on ``exports[p]``: the
nodes of p that lie in some other share's tile, whose λ that share moves with it. A share
reads the exports of every region its tile reaches: on a grid of tiles its up to eight
neighbours, edges and corners alike, since the plan goes by node sets. Only values travel;
every process derives the same plan from the job, the assignment (all shares, sent with
it) and the halo, so a message is checked by its shape.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from inkjet import _kernels
from inkjet.model.grid import Grid
from inkjet.model.regions import Region
from inkjet.model.tiles import Halo, Tile


@dataclass(frozen=True)
class Placement:
    """Where values of a source land in a tile: ``tile_values[positions] = values[picks]``."""

    positions: np.ndarray
    picks: np.ndarray

    @classmethod
    def of(cls, tile: Tile, nodes: np.ndarray) -> Placement:
        inside = tile.contains(nodes)
        return cls(tile.local(nodes[inside]), np.flatnonzero(inside))

    def put(self, values: np.ndarray, tile_values: np.ndarray) -> None:
        """``tile_values[positions] = values[picks]``, row by row (lanes as columns).

        Compiled: numpy's fancy indexing takes a temporary and costs several times as much,
        and a tray tile places about 86,000 halo rows per iteration.
        """
        _kernels.put_rows(values, self.picks, tile_values, self.positions)


def take_rows(values: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """``values[rows]`` for (nodes, lanes) values, compiled as :meth:`Placement.put` is."""
    taken = np.empty((rows.size, values.shape[1]))
    _kernels.take_rows(values, rows, taken)
    return taken


@dataclass(frozen=True)
class ExchangePlan:
    """The exchange pattern of one assignment, identical in every worker."""

    regions: list[Region]
    shares: list[list[int]]  # regions of each share, sorted; shares ordered by first region
    tiles: list[Tile]
    owner: np.ndarray  # share of each region
    exports: list[np.ndarray]  # per region: its nodes other shares' tiles hold (sorted)
    readers: list[set[int]]  # per region: the other shares that read its exports

    @classmethod
    def build(
        cls, grid: Grid, regions: list[Region], shares: list[list[int]], halo: Halo
    ) -> ExchangePlan:
        shares = sorted(sorted(s) for s in shares)
        held = [r for s in shares for r in s]
        if sorted(held) != list(range(len(regions))):
            raise ValueError(
                f"the shares {shares} must hold each of the {len(regions)} regions exactly once"
            )
        tiles = [share_tile(grid, [regions[j] for j in s], halo) for s in shares]
        owner = np.empty(len(regions), dtype=np.int64)
        for k, share in enumerate(shares):
            owner[share] = k
        exports, readers = [], []
        for region in regions:
            inside = np.zeros(region.nodes.size, dtype=bool)
            reading = set()
            for k, tile in enumerate(tiles):
                if k == owner[region.index] or not tile.overlaps(region.x_range, region.y_range):
                    continue
                inside |= tile.contains(region.nodes)
                reading.add(k)
            exports.append(region.nodes[inside])
            readers.append(reading)
        return cls(regions, shares, tiles, owner, exports, readers)

    def share_of(self, region: int) -> int:
        return int(self.owner[region])

    def lead(self, share: int) -> int:
        return lead(self.shares[share])

    def sources(self, share: int) -> list[int]:
        """Regions of other shares its tile reaches: their starts and exports it reads."""
        return [p for p, r in enumerate(self.readers) if share in r]

    def view(self, share: int, nodes: np.ndarray) -> ShareExchange:
        """Share ``share``'s part of the plan, whose own nodes are ``nodes`` (sorted)."""
        tile, sources = self.tiles[share], self.sources(share)
        held = self.shares[share]
        return ShareExchange(
            sources=sources,
            starts={j: Placement.of(tile, self.regions[j].nodes) for j in held + sources},
            imports={p: Placement.of(tile, self.exports[p]) for p in sources},
            exports={j: np.searchsorted(nodes, self.exports[j]) for j in held if self.readers[j]},
        )


@dataclass(frozen=True)
class ShareExchange:
    """What one share sends and receives, worked out once per assignment so that an
    iteration only copies values."""

    sources: list[int]  # regions of other shares its tile reaches
    starts: dict[int, Placement]  # own and source regions: where their start values land
    imports: dict[int, Placement]  # source regions: where their exports land in the tile
    exports: dict[int, np.ndarray]  # own regions others read: their exports' rows in ours


def lead(share: Sequence[int]) -> int:
    """The region that names a share in its ready, sums and final messages: its first."""
    return min(share)


def leads_of(shares: Sequence[Sequence[int]]) -> list[int]:
    """The lead (:func:`lead`) of each share, in the shares' order."""
    return [lead(share) for share in shares]


def share_nodes(regions: list[Region], share: Sequence[int]) -> np.ndarray:
    """The nodes a share owns (sorted): its vectors' rows, in every process."""
    return np.sort(np.concatenate([regions[j].nodes for j in share]))


def share_tile(grid: Grid, regions: list[Region], halo: Halo) -> Tile:
    """What a share's operator covers: its regions' bounding rectangle widened by ``halo``."""
    x_range = min(r.x_range[0] for r in regions), max(r.x_range[1] for r in regions)
    y_range = min(r.y_range[0] for r in regions), max(r.y_range[1] for r in regions)
    return Tile.around(grid, x_range, y_range, halo)
