"""Printing paths: the order in which the nozzle visits the nodes of one layer (paper Fig. 2).

A path is a permutation of the node indices; time step k deposits the droplet of node
``path[k]``. New path types register themselves in ``PATHS``.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from inkjet.model.grid import Grid


def raster(grid: Grid) -> np.ndarray:
    """Row by row, every row left to right."""
    return np.arange(grid.n)


def serpentine(grid: Grid) -> np.ndarray:
    """Row by row, reversing direction on every other row (boustrophedon)."""
    rows = np.arange(grid.n).reshape(grid.ny, grid.nx)
    rows[1::2] = rows[1::2, ::-1]
    return rows.ravel()


PATHS: dict[str, Callable[[Grid], np.ndarray]] = {"raster": raster, "serpentine": serpentine}


def printing_path(kind: str, grid: Grid) -> np.ndarray:
    """The node order of path type ``kind``."""
    try:
        return PATHS[kind](grid)
    except KeyError:
        raise ValueError(f"unknown path {kind!r}; allowed: {sorted(PATHS)}") from None
