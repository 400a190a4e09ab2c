"""Which regions go together into one worker's tile: the tiling tx × ty, picked or forced.

The regions form a px × py grid (:func:`inkjet.model.regions.partition`). A tiling groups their
columns into tx near-equal runs and their rows into ty, so every tile is a rectangle of
whole regions, and a worker holds one tile. A worker's sweeps cover its tile with the halo,
and an iteration waits for the slowest worker, so the picker takes, among the tilings of at
most as many tiles as workers, the one whose largest tile with its halo has the fewest
nodes; of those, the one whose largest own tile is smallest (its vector work), then the
fewest tiles (fewer messages).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from inkjet.model.grid import Grid
from inkjet.model.regions import cuts
from inkjet.model.tiles import Halo, widen


@dataclass(frozen=True)
class Tiling:
    """``tx`` tiles across (along x) times ``ty`` down."""

    tx: int
    ty: int

    @property
    def count(self) -> int:
        return self.tx * self.ty


@dataclass(frozen=True)
class RegionGrid:
    """The px × py regions of a job, by the x range of each column and y range of each row."""

    columns: list[tuple[int, int]]
    rows: list[tuple[int, int]]
    grid: Grid

    @classmethod
    def of(cls, grid: Grid, px: int, py: int) -> RegionGrid:
        """The regions of :func:`inkjet.model.regions.partition` into ``px × py``."""
        return cls(cuts(grid.nx, px), cuts(grid.ny, py), grid)

    @property
    def px(self) -> int:
        return len(self.columns)

    @property
    def py(self) -> int:
        return len(self.rows)

    def tiles(self, tiling: Tiling) -> list[list[int]]:
        """The regions of each tile (sorted), tiles numbered row-major."""
        return [
            sorted(int(j * self.px + i) for j in down for i in across)
            for down in _runs(self.py, tiling.ty)
            for across in _runs(self.px, tiling.tx)
        ]

    def largest(self, tiling: Tiling, halo: Halo) -> tuple[int, int]:
        """(nodes with the halo, own nodes) of the tiling's largest tile.

        A tile is a run of region columns times a run of region rows, so the largest is the
        widest run times the tallest.
        """
        g = self.grid
        widths = _spans(self.columns, tiling.tx, halo.x_minus, halo.x_plus, g.nx)
        heights = _spans(self.rows, tiling.ty, halo.y_minus, halo.y_plus, g.ny)
        (wide, own_wide), (tall, own_tall) = (
            tuple(map(max, zip(*spans, strict=True))) for spans in (widths, heights)
        )
        return wide * tall, own_wide * own_tall

    def narrowest(self, tiling: Tiling) -> tuple[int, int]:
        """(columns, rows) of the narrowest and of the shortest tile."""
        g = self.grid
        return (
            min(own for _, own in _spans(self.columns, tiling.tx, 0, 0, g.nx)),
            min(own for _, own in _spans(self.rows, tiling.ty, 0, 0, g.ny)),
        )


def pick_tiling(regions: RegionGrid, workers: int, halo: Halo) -> Tiling:
    """The tiling of at most ``workers`` tiles whose largest tile with its halo is smallest."""
    candidates = [
        Tiling(tx, ty)
        for tx in range(1, min(regions.px, workers) + 1)
        for ty in range(1, min(regions.py, workers // tx) + 1)
    ]
    return min(candidates, key=lambda t: (*regions.largest(t, halo), t.count, t.tx))


def tiling_refusal(regions: RegionGrid, tiling: Tiling, halo: Halo) -> str:
    """Why ``tiling`` cannot be used for these regions and halo, or "".

    Tiles are unions of whole regions, and a tile cut along an axis must be at least as
    wide as the halo its neighbours reach into it with, so a share reads its eight
    neighbours at most.
    """
    name = f"controller.tiles [{tiling.tx}, {tiling.ty}]"
    too_many = count_refusal(tiling, regions.px, regions.py)
    if too_many:
        return too_many
    narrowest = regions.narrowest(tiling)
    axes = (
        ("tx", "columns wide", tiling.tx, max(halo.x_minus, halo.x_plus), 0),
        ("ty", "rows tall", tiling.ty, max(halo.y_minus, halo.y_plus), 1),
    )
    for figure, unit, parts, reach, axis in axes:
        if parts > 1 and narrowest[axis] < reach:
            fits = max(
                (p for p in range(1, parts) if _fits(regions, tiling, axis, p, reach)), default=1
            )
            return (
                f"{name}: the smallest tile is {narrowest[axis]} {unit}, less than the halo "
                f"of {reach} its neighbours reach into it with; at most {figure} = {fits} "
                "fits, or leave controller.tiles out to have it picked"
            )
    return ""


def count_refusal(tiling: Tiling, px: int, py: int) -> str:
    """Why ``tiling`` cannot group ``px × py`` regions into tiles of whole regions, or ""."""
    if min(tiling.tx, tiling.ty) < 1:
        return f"controller.tiles [{tiling.tx}, {tiling.ty}] must be at least 1 × 1"
    if tiling.tx > px or tiling.ty > py:
        return (
            f"controller.tiles [{tiling.tx}, {tiling.ty}] asks for more tiles than the "
            f"{px} × {py} regions (controller.regions) allow: tiles are whole regions, so "
            f"at most {px} across and {py} down"
        )
    return ""


def deal(tiles: list[list[int]], count: int) -> list[list[int]]:
    """Tiles for ``count`` holders: consecutive runs of tiles (one each when there are
    enough holders), each run the regions one worker holds."""
    return [
        sorted(r for t in run for r in tiles[t])
        for run in _runs(len(tiles), min(count, len(tiles)))
    ]


def _fits(regions: RegionGrid, tiling: Tiling, axis: int, parts: int, reach: int) -> bool:
    trial = Tiling(parts, tiling.ty) if axis == 0 else Tiling(tiling.tx, parts)
    return regions.narrowest(trial)[axis] >= reach


def _runs(count: int, parts: int) -> list[np.ndarray]:
    """``0 … count − 1`` in ``parts`` consecutive runs whose lengths differ by one at most."""
    return np.array_split(np.arange(count), parts)


def _spans(
    ranges: list[tuple[int, int]], parts: int, minus: int, plus: int, extent: int
) -> list[tuple[int, int]]:
    """(length with the halo, own length) of each run of consecutive ``ranges``."""
    spans = []
    for run in _runs(len(ranges), parts):
        first, last = ranges[run[0]][0], ranges[run[-1]][1]
        spans.append((widen(first, last, minus, plus, extent)[1], last - first + 1))
    return spans
