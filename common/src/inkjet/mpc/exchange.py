"""Which nodes each region sends its neighbours, and where each receiver puts them.

Every share (a set of regions, held by one process) has an operator that covers the
share's rows widened by the halo twice (:func:`share_band`). Per iteration, region p
publishes its gradient on ``exports[p]``: the nodes of p that lie in some other share's
band, whose λ that share moves with it. A share reads the exports of every region its band
reaches. Only values travel; every process derives the same plan from the job, the
assignment (all shares, sent with it) and the halo, so a message is checked by its shape.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from inkjet.grid import Grid
from inkjet.regions import Region
from inkjet.sweep import Band


@dataclass(frozen=True)
class Placement:
    """Where values of a source land in a band: ``band_values[positions] = values[picks]``."""

    positions: np.ndarray
    picks: np.ndarray

    @classmethod
    def of(cls, band: Band, nodes: np.ndarray) -> Placement:
        inside = band.contains(nodes)
        return cls(band.local(nodes[inside]), np.flatnonzero(inside))


@dataclass(frozen=True)
class ExchangePlan:
    """The exchange pattern of one assignment, identical in every worker."""

    regions: list[Region]
    shares: list[list[int]]  # regions of each share, sorted; shares ordered by first region
    bands: list[Band]
    owner: np.ndarray  # share of each region
    exports: list[np.ndarray]  # per region: its nodes other shares' bands hold (sorted)
    readers: list[set[int]]  # per region: the other shares that read its exports

    @classmethod
    def build(
        cls, grid: Grid, regions: list[Region], shares: list[list[int]], halo_rows: int
    ) -> ExchangePlan:
        shares = sorted(sorted(s) for s in shares)
        held = [r for s in shares for r in s]
        if sorted(held) != list(range(len(regions))):
            raise ValueError(
                f"the shares {shares} must hold each of the {len(regions)} regions exactly once"
            )
        bands = [share_band(grid, [regions[j] for j in s], halo_rows) for s in shares]
        owner = np.empty(len(regions), dtype=np.int64)
        for k, share in enumerate(shares):
            owner[share] = k
        exports, readers = [], []
        for region in regions:
            reading = [
                k
                for k, band in enumerate(bands)
                if k != owner[region.index] and band.contains(region.nodes).any()
            ]
            inside = np.zeros(region.nodes.size, dtype=bool)
            for k in reading:
                inside |= bands[k].contains(region.nodes)
            exports.append(region.nodes[inside])
            readers.append(set(reading))
        return cls(regions, shares, bands, owner, exports, readers)

    def share_of(self, region: int) -> int:
        return int(self.owner[region])

    def lead(self, share: int) -> int:
        return lead(self.shares[share])

    def sources(self, share: int) -> list[int]:
        """Regions of other shares its band reaches: their starts and exports it reads."""
        return [p for p, r in enumerate(self.readers) if share in r]

    def view(self, share: int, nodes: np.ndarray) -> ShareExchange:
        """Share ``share``'s part of the plan, whose own nodes are ``nodes`` (sorted)."""
        band, sources = self.bands[share], self.sources(share)
        held = self.shares[share]
        return ShareExchange(
            sources=sources,
            starts={j: Placement.of(band, self.regions[j].nodes) for j in held + sources},
            imports={p: Placement.of(band, self.exports[p]) for p in sources},
            exports={j: np.searchsorted(nodes, self.exports[j]) for j in held if self.readers[j]},
        )


@dataclass(frozen=True)
class ShareExchange:
    """What one share sends and receives, worked out once per assignment so that an
    iteration only copies values."""

    sources: list[int]  # regions of other shares its band reaches
    starts: dict[int, Placement]  # own and source regions: where their start values land
    imports: dict[int, Placement]  # source regions: where their exports land in the band
    exports: dict[int, np.ndarray]  # own regions others read: their exports' rows in ours


def lead(share: Sequence[int]) -> int:
    """The region that names a share in its ready, sums and final messages: its first."""
    return min(share)


def share_nodes(regions: list[Region], share: Sequence[int]) -> np.ndarray:
    """The nodes a share owns (sorted): its vectors' rows, in every process."""
    return np.sort(np.concatenate([regions[j].nodes for j in share]))


def share_band(grid: Grid, regions: list[Region], halo_rows: int) -> Band:
    """The rows a share's operator covers: its regions' rows widened by twice ``halo_rows``.

    One halo makes the adjoint sweep, and with it the local minimum, exact on the regions'
    rows and one halo around them; that is the second halo the forward sweep of the
    gradient reads, so the gradient is exact on the regions' rows from λ alone.
    """
    first = min(r.y_range[0] for r in regions)
    last = max(r.y_range[1] for r in regions)
    return Band.around(grid, first, last, 2 * halo_rows)
