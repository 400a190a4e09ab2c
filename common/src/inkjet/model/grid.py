"""The printing grid and its graph: nodes, links and the incidence matrix D (paper eq. 2).

Nodes are numbered row-major, ``i = iy * nx + ix``. Links join 4-neighbours and point in
the +x or +y direction: horizontal links come first, then vertical ones. The pitch may differ
between the axes (a 600 × 300 dpi head): node (ix, iy) stands for a ``pitch_x × pitch_y`` cell.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import TYPE_CHECKING, overload

import numpy as np

if TYPE_CHECKING:  # scipy is loaded where a matrix is built, not by every command
    import scipy.sparse as sp

AxisValue = float | tuple[float, float]
"""A setting for both axes, or (along x, along y)."""

PitchMM = AxisValue
"""A grid pitch (mm): one number for both axes, or (x, y)."""


def per_axis(value: float | tuple[float, float]) -> tuple[float, float]:
    """(along x, along y) of one value for both axes or of a pair."""
    return (value[0], value[1]) if isinstance(value, tuple | list) else (value, value)


def axis_value(
    value: object, name: str, low: float, high: float, unit: str = ""
) -> float | tuple[float, float]:
    """A setting given for both axes or per axis, checked: one number, or a pair [x, y]
    (kept a pair), each > ``low`` and ≤ ``high``. The message names what is allowed."""
    pair = isinstance(value, list | tuple)
    numbers = list(value) if isinstance(value, list | tuple) else [value]
    if (pair and len(numbers) != 2) or not all(
        isinstance(v, int | float) and not isinstance(v, bool) for v in numbers
    ):
        kind = f" ({unit})" if unit else ""
        raise ValueError(f"must be one number or a pair [x, y] of numbers{kind}, got {value!r}")
    checked = [float(v) for v in numbers]  # type: ignore[arg-type]
    if not all(low < v <= high for v in checked):
        unit = f" {unit}" if unit else ""
        raise ValueError(f"every {name} must be > {low:g} and ≤ {high:g}{unit}, got {value!r}")
    return (checked[0], checked[1]) if pair else checked[0]


def nodes_per_mean_pitch(pitch: PitchMM) -> tuple[float, float]:
    """How many nodes along x and along y one mean pitch √(p_x p_y) spans.

    Round things (a droplet, a placement error) given in mean pitches keep their physical
    size on an anisotropic grid: they cover more nodes along the finer axis. Both are 1
    on a square grid.
    """
    pitch_x, pitch_y = per_axis(pitch)
    return float(np.sqrt(pitch_y / pitch_x)), float(np.sqrt(pitch_x / pitch_y))


@dataclass(frozen=True)
class Grid:
    """An ``nx × ny`` grid of nodes, ``pitch_x`` apart along x and ``pitch_y`` along y (mm).

    ``pitch_y`` defaults to ``pitch_x``: one pitch means a square grid.
    """

    nx: int
    ny: int
    pitch_x: float = 0.125
    pitch_y: float = None  # type: ignore[assignment]  # None: pitch_x, set in __post_init__

    def __post_init__(self) -> None:
        if self.pitch_y is None:
            object.__setattr__(self, "pitch_y", self.pitch_x)
        if self.nx < 2 or self.ny < 2:
            raise ValueError(f"grid must be at least 2 × 2 nodes, got {self.nx} × {self.ny}")
        if not (self.pitch_x > 0 and self.pitch_y > 0):
            raise ValueError(
                f"pitch_x and pitch_y must be positive, got {self.pitch_x} and {self.pitch_y}"
            )

    @property
    def n(self) -> int:
        """Number of nodes."""
        return self.nx * self.ny

    @property
    def cell_area(self) -> float:
        """Area (mm²) one node stands for; height × cell_area is volume."""
        return self.pitch_x * self.pitch_y

    @property
    def square(self) -> bool:
        """One pitch on both axes: every link carries K itself."""
        return self.pitch_x == self.pitch_y

    @property
    def pitch_mm(self) -> PitchMM:
        """The pitch as a job writes it: one number for a square grid, else (x, y)."""
        return self.pitch_x if self.square else (self.pitch_x, self.pitch_y)

    @property
    def n_horizontal_links(self) -> int:
        return self.ny * (self.nx - 1)

    @property
    def n_links(self) -> int:
        return self.n_horizontal_links + (self.ny - 1) * self.nx

    @overload
    def node(self, ix: int, iy: int) -> int: ...
    @overload
    def node(self, ix: np.ndarray, iy: np.ndarray) -> np.ndarray: ...
    def node(self, ix: np.ndarray | int, iy: np.ndarray | int) -> np.ndarray | int:
        return iy * self.nx + ix

    @overload
    def coords(self, node: int) -> tuple[int, int]: ...
    @overload
    def coords(self, node: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...
    def coords(self, node: np.ndarray | int) -> tuple[np.ndarray | int, np.ndarray | int]:
        """(ix, iy) of a node index."""
        return node % self.nx, node // self.nx

    @cached_property
    def link_ends(self) -> tuple[np.ndarray, np.ndarray]:
        """(start node, end node) of every link, in link order."""
        ix, iy = np.meshgrid(np.arange(self.nx - 1), np.arange(self.ny), indexing="xy")
        h_start = (iy * self.nx + ix).ravel()
        ix, iy = np.meshgrid(np.arange(self.nx), np.arange(self.ny - 1), indexing="xy")
        v_start = (iy * self.nx + ix).ravel()
        start = np.concatenate([h_start, v_start])
        end = np.concatenate([h_start + 1, v_start + self.nx])
        return start, end

    def incidence(self) -> sp.csc_matrix:
        """Incidence matrix D (n × l), eq. 2: +1 where a link ends, −1 where it starts."""
        import scipy.sparse as sp

        start, end = self.link_ends
        links = np.arange(self.n_links)
        rows = np.concatenate([end, start])
        cols = np.concatenate([links, links])
        vals = np.concatenate([np.ones(self.n_links), -np.ones(self.n_links)])
        return sp.csc_matrix((vals, (rows, cols)), shape=(self.n, self.n_links))

    def links_in_box(self, x0: int, x1: int, y0: int, y1: int) -> np.ndarray:
        """Ids of links whose both ends lie in the box [x0, x1] × [y0, y1] (inclusive)."""
        hx, hy = np.meshgrid(np.arange(x0, x1), np.arange(y0, y1 + 1), indexing="xy")
        horizontal = (hy * (self.nx - 1) + hx).ravel()
        vx, vy = np.meshgrid(np.arange(x0, x1 + 1), np.arange(y0, y1), indexing="xy")
        vertical = (self.n_horizontal_links + vy * self.nx + vx).ravel()
        return np.concatenate([horizontal, vertical])

    def nodes_in_box(self, x0: int, x1: int, y0: int, y1: int) -> np.ndarray:
        ix, iy = np.meshgrid(np.arange(x0, x1 + 1), np.arange(y0, y1 + 1), indexing="xy")
        return (iy * self.nx + ix).ravel()

    def to_map(self, values: np.ndarray) -> np.ndarray:
        """A node vector as an (ny, nx) image, row iy = y."""
        return np.asarray(values).reshape(self.ny, self.nx)
