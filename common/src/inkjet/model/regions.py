"""Rectangular partition of the grid into ``px × py`` regions (paper Fig. 5)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from inkjet.model.grid import Grid


@dataclass(frozen=True)
class Region:
    """One region: its index and the grid nodes it owns (sorted)."""

    index: int
    nodes: np.ndarray
    x_range: tuple[int, int]
    y_range: tuple[int, int]


def partition(grid: Grid, px: int, py: int) -> list[Region]:
    """Split the grid into px columns × py rows of near-equal rectangles, numbered row-major."""
    if px < 1 or py < 1:
        raise ValueError(f"partition must have at least 1 × 1 regions, got {px} × {py}")
    if px > grid.nx or py > grid.ny:
        raise ValueError(
            f"partition {px} × {py} does not fit the {grid.nx} × {grid.ny} grid: "
            f"at most {grid.nx} regions across and {grid.ny} down"
        )
    regions: list[Region] = []
    for y_range in cuts(grid.ny, py):
        for x_range in cuts(grid.nx, px):
            nodes = grid.nodes_in_box(*x_range, *y_range)
            regions.append(Region(len(regions), np.sort(nodes), x_range, y_range))
    return regions


def cuts(extent: int, parts: int) -> list[tuple[int, int]]:
    """``0 … extent − 1`` in ``parts`` near-equal runs, as (first, last) each."""
    return [(int(run[0]), int(run[-1])) for run in np.array_split(np.arange(extent), parts)]
