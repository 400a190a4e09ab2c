"""Which price and primal entries each region sends, and where each receiver puts them.

Region p publishes one price message per iteration: λ_p at ``price_export[p]``, the sorted
global λ indices of its own rows that any other region's local problem reads. Likewise one
primal message: x_p at ``primal_export[p]``. Only values travel; sender and receiver derive
the same index sets from the same problem, so a message is checked by its length alone.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from inkjet.mpc.problem import MPCProblem
from inkjet.regions import Region


@dataclass(frozen=True)
class Gather:
    """How to fill a halo vector: ``halo[positions] = source[picks]`` for each source region."""

    sources: tuple[tuple[int, np.ndarray, np.ndarray], ...]  # (region, positions, picks)

    @property
    def regions(self) -> list[int]:
        return [region for region, _, _ in self.sources]

    def fill(self, size: int, values: dict[int, np.ndarray]) -> np.ndarray:
        halo = np.empty(size)
        for region, positions, picks in self.sources:
            halo[positions] = values[region][picks]
        return halo


@dataclass(frozen=True)
class RegionIndex:
    """Global index sets of one region, as :class:`inkjet.mpc.dmpc.RegionStep` computes them."""

    columns: np.ndarray
    rows: np.ndarray
    price_halo: np.ndarray
    primal_halo: np.ndarray


@dataclass(frozen=True)
class HaloPlan:
    """The exchange pattern of a partitioned problem, identical in every process."""

    regions: list[RegionIndex]
    price_export: list[np.ndarray]  # per region p: λ indices of rows_p others read (sorted)
    primal_export: list[np.ndarray]  # per region p: x indices of columns_p others read
    price_gather: list[Gather]  # per region j: how to assemble λ[price_halo_j]
    primal_gather: list[Gather]  # per region j: how to assemble x[primal_halo_j]
    price_picks: list[np.ndarray]  # per region p: price_export[p] as positions in rows_p
    primal_picks: list[np.ndarray]  # per region p: primal_export[p] as positions in columns_p
    price_readers: list[set[int]]  # per region p: the other regions that read its prices
    primal_readers: list[set[int]]

    @classmethod
    def build(cls, problem: MPCProblem, regions: list[Region]) -> HaloPlan:
        n = problem.n
        f_csc, f_csr = sp.csc_matrix(problem.F), sp.csr_matrix(problem.F)
        owner = np.empty(n, dtype=np.int64)
        for region in regions:
            owner[region.nodes] = region.index
        index = []
        for region in regions:
            columns, rows = region_columns(problem, region), region_rows(problem, region)
            index.append(
                RegionIndex(
                    columns,
                    rows,
                    np.unique(f_csc[:, columns].indices),
                    np.unique(f_csr[rows, :].indices),
                )
            )
        price_export = _exports([r.rows for r in index], [r.price_halo for r in index])
        primal_export = _exports([r.columns for r in index], [r.primal_halo for r in index])
        price_gather = [
            _gather(j, r.price_halo, owner[r.price_halo % n], r.rows, price_export)
            for j, r in enumerate(index)
        ]
        primal_gather = [
            _gather(j, r.primal_halo, owner[r.primal_halo % n], r.columns, primal_export)
            for j, r in enumerate(index)
        ]
        return cls(
            index,
            price_export,
            primal_export,
            price_gather,
            primal_gather,
            [np.searchsorted(r.rows, e) for r, e in zip(index, price_export, strict=True)],
            [np.searchsorted(r.columns, e) for r, e in zip(index, primal_export, strict=True)],
            _readers(price_gather),
            _readers(primal_gather),
        )

    def price_sources(self, region: int) -> list[int]:
        """Other regions whose price messages region ``region`` waits for."""
        return [p for p in self.price_gather[region].regions if p != region]

    def primal_sources(self, region: int) -> list[int]:
        return [p for p in self.primal_gather[region].regions if p != region]

    def price_values(self, region: int, own_prices: np.ndarray) -> np.ndarray:
        """What region ``region`` publishes from its λ (indexed like its rows)."""
        return own_prices[self.price_picks[region]]

    def primal_values(self, region: int, own_x: np.ndarray) -> np.ndarray:
        return own_x[self.primal_picks[region]]


def region_rows(problem: MPCProblem, region: Region) -> np.ndarray:
    """Global λ indices of a region: its nodes in every horizon block (as RegionStep.rows)."""
    return (np.arange(problem.horizon)[:, None] * problem.n + region.nodes[None, :]).ravel()


def region_columns(problem: MPCProblem, region: Region) -> np.ndarray:
    """Global x indices of a region: its nodes in every e and u block (as RegionStep.columns)."""
    return (np.arange(2 * problem.horizon)[:, None] * problem.n + region.nodes[None, :]).ravel()


def _exports(owned: list[np.ndarray], reads: list[np.ndarray]) -> list[np.ndarray]:
    """Per region, the owned indices that some other region reads."""
    exports = []
    for p, mine in enumerate(owned):
        others = [reads[j] for j in range(len(owned)) if j != p]
        wanted = np.unique(np.concatenate(others)) if others else np.empty(0, dtype=np.int64)
        exports.append(np.intersect1d(mine, wanted, assume_unique=True))
    return exports


def _readers(gathers: list[Gather]) -> list[set[int]]:
    readers: list[set[int]] = [set() for _ in gathers]
    for j, gather in enumerate(gathers):
        for p in gather.regions:
            if p != j:
                readers[p].add(j)
    return readers


def _gather(
    j: int, halo: np.ndarray, owners: np.ndarray, own: np.ndarray, exports: list[np.ndarray]
) -> Gather:
    """Sources of region j's halo: its own vector for its entries, exports for the rest."""
    sources = []
    for p in np.unique(owners).tolist():
        positions = np.flatnonzero(owners == p)
        table = own if p == j else exports[p]
        sources.append((p, positions, np.searchsorted(table, halo[positions])))
    return Gather(tuple(sources))
