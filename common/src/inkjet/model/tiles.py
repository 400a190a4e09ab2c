"""Tiles: the rectangles of grid nodes a sweep holds, and the halo that widens a share's.

A share's operator covers its *tile*: the bounding rectangle of its regions, widened on
every side by the halo its sweeps need there (:mod:`inkjet.model.halo` measures it). A tile's
vectors are stored tile-locally, row-major with ``cols`` nodes a row. A band of full rows is
the tile with ``col0 = 0, cols = nx``; the whole grid is the tile of all rows.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from inkjet.model.grid import Grid


@dataclass(frozen=True)
class Halo:
    """How far a tile reaches past its own nodes on each side, in nodes.

    ``y_minus`` rows toward y = 0 (above, in the grid's maps), ``y_plus`` rows toward
    y = ny − 1, ``x_minus`` and ``x_plus`` columns toward x = 0 and x = nx − 1.
    """

    y_minus: int
    y_plus: int
    x_minus: int
    x_plus: int

    @classmethod
    def uniform(cls, reach: int) -> Halo:
        return cls(reach, reach, reach, reach)

    def union(self, other: Halo) -> Halo:
        """The larger reach on every side: what serves both halos."""
        return Halo(
            max(self.y_minus, other.y_minus),
            max(self.y_plus, other.y_plus),
            max(self.x_minus, other.x_minus),
            max(self.x_plus, other.x_plus),
        )


@dataclass(frozen=True)
class Halos:
    """The halo of each sweep: what the forward and what the adjoint sweep needs."""

    forward: Halo
    adjoint: Halo

    @property
    def union(self) -> Halo:
        """The halo of one operator that serves both sweeps."""
        return self.forward.union(self.adjoint)

    @property
    def chained(self) -> Halo:
        """The forward reach, and the adjoint's past it, on every side.

        λ on a tile so widened makes the local minimum (an adjoint sweep) exact on the own
        nodes and the forward reach around them, which is all the gradient's forward sweep
        reads: the gradient on the own nodes is exact from λ alone (Algorithm 1 needs no
        primal values from the neighbours).
        """
        f, a = self.forward, self.adjoint
        return Halo(
            f.y_minus + a.y_minus, f.y_plus + a.y_plus, f.x_minus + a.x_minus, f.x_plus + a.x_plus
        )


def widen(first: int, last: int, minus: int, plus: int, extent: int) -> tuple[int, int]:
    """(start, length) of ``first … last`` widened by ``minus`` and ``plus``, cut at 0 … extent."""
    start = max(first - minus, 0)
    return start, min(last + plus, extent - 1) - start + 1


@dataclass(frozen=True)
class Tile:
    """Grid rows ``[row0, row0 + rows)`` × columns ``[col0, col0 + cols)``, held by a sweep."""

    grid: Grid
    row0: int
    rows: int
    col0: int
    cols: int

    def __post_init__(self) -> None:
        g = self.grid
        rows_fit = 0 <= self.row0 < self.row0 + self.rows <= g.ny
        if not (rows_fit and 0 <= self.col0 < self.col0 + self.cols <= g.nx):
            raise ValueError(f"{self} does not lie in the {g.nx} × {g.ny} grid")

    @classmethod
    def whole(cls, grid: Grid) -> Tile:
        return cls(grid, 0, grid.ny, 0, grid.nx)

    @classmethod
    def of_rows(cls, grid: Grid, row0: int, rows: int) -> Tile:
        """The band of full rows ``[row0, row0 + rows)``."""
        return cls(grid, row0, rows, 0, grid.nx)

    @classmethod
    def around(
        cls, grid: Grid, x_range: tuple[int, int], y_range: tuple[int, int], halo: Halo
    ) -> Tile:
        """The box ``x_range × y_range`` (inclusive) widened by ``halo``, cut at the grid."""
        row0, rows = widen(*y_range, halo.y_minus, halo.y_plus, grid.ny)
        col0, cols = widen(*x_range, halo.x_minus, halo.x_plus, grid.nx)
        return cls(grid, row0, rows, col0, cols)

    @property
    def n(self) -> int:
        return self.rows * self.cols

    @property
    def x_range(self) -> tuple[int, int]:
        return self.col0, self.col0 + self.cols - 1

    @property
    def y_range(self) -> tuple[int, int]:
        return self.row0, self.row0 + self.rows - 1

    @cached_property
    def nodes(self) -> np.ndarray:
        """Global indices of the tile's nodes in tile-local order: a whole-grid vector's
        values on the tile are ``vector[tile.nodes]``."""
        ys = np.arange(self.row0, self.row0 + self.rows, dtype=np.int64)
        xs = np.arange(self.col0, self.col0 + self.cols, dtype=np.int64)
        return (ys[:, None] * self.grid.nx + xs[None, :]).ravel()

    def contains(self, nodes: np.ndarray) -> np.ndarray:
        x, y = self.grid.coords(np.asarray(nodes))
        return (
            (y >= self.row0)
            & (y < self.row0 + self.rows)
            & (x >= self.col0)
            & (x < self.col0 + self.cols)
        )

    def local(self, nodes: np.ndarray) -> np.ndarray:
        """Tile-local indices of global nodes that lie in the tile."""
        x, y = self.grid.coords(np.asarray(nodes))
        return (y - self.row0) * self.cols + (x - self.col0)

    def overlaps(self, x_range: tuple[int, int], y_range: tuple[int, int]) -> bool:
        """Whether the box ``x_range × y_range`` (inclusive) shares a node with the tile."""
        (x0, x1), (y0, y1) = self.x_range, self.y_range
        return x_range[0] <= x1 and x0 <= x_range[1] and y_range[0] <= y1 and y0 <= y_range[1]
