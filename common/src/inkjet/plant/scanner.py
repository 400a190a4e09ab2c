"""Emulation of a line-profile laser scanner (Keyence LJ-G030-like) measuring each layer.

Geometry: node (ix, iy) sits at the centre of its cell, at ((ix + ½)·p_x, (iy + ½)·p_y) mm, so
the part covers [0, nx·p_x] × [0, ny·p_y]. The true surface between nodes is the bilinear
interpolant of the node heights, extended linearly over the outer half cells (so a sloped
plane stays a plane up to the border).

A profile is a line along x of ``points_per_profile`` equally spaced points across
``profile_width_mm``. The head sweeps along y and takes a profile every
``profile_spacing_mm`` (default: the grid pitch along y, one profile through every row of
nodes), at
y = (j + ½)·spacing. If the part is wider than one profile, profiles are tiled side by side;
the tiled span is centred on the part, and points off the part are discarded.

Each point gets Gaussian noise, is quantised to the height resolution and is dropped (NaN)
with a fixed probability. The valid points falling in a grid cell are averaged; a cell with
no valid point is filled from its neighbours by normalised convolution (the mean of the
filled cells among its 8 neighbours, repeated until every cell has a value). Heights are
never filled with zeros.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field

import numpy as np

from inkjet.config import ScannerConfig
from inkjet.model.grid import Grid

UM = 1e-3
"""One micrometre in mm."""

SCANNER_STREAM = 0x5CA
"""Third seed word, so the scanner's noise never repeats the printer's (seed, layer) draws."""


POINTS_AT_ONCE = 1 << 22
"""Scan points a scan draws and resamples at a time (:meth:`Scanner.profile_blocks`)."""


@dataclass(frozen=True)
class ScanProfiles:
    """Raw scan points on the part: positions (mm) and measured heights (mm, NaN = dropout)."""

    x: np.ndarray  # (p,) along a profile
    y: np.ndarray  # (q,) one per profile line
    z: np.ndarray  # (q, p)


@dataclass(frozen=True)
class Scanner:
    """Measures a height map the way a line-profile scanner would, seeded per (seed, layer)."""

    grid: Grid
    config: ScannerConfig = field(default_factory=ScannerConfig)
    seed: int = 0

    @property
    def spacing(self) -> float:
        return self.config.profile_spacing_mm or self.grid.pitch_y

    def point_positions(self) -> tuple[np.ndarray, np.ndarray]:
        """x of the points on the part (tiled profiles, centred) and y of the profile lines."""
        c = self.config
        width = self.grid.nx * self.grid.pitch_x
        tiles = int(np.ceil(width / c.profile_width_mm - 1e-9))
        step = c.profile_width_mm / c.points_per_profile
        start = 0.5 * (width - tiles * c.profile_width_mm)
        x = start + (np.arange(tiles * c.points_per_profile) + 0.5) * step
        x = x[(x >= 0) & (x < width)]
        height = self.grid.ny * self.grid.pitch_y
        y = (np.arange(int(np.ceil(height / self.spacing))) + 0.5) * self.spacing
        return x, y[y < height]

    def true_surface(self, heights_by_node: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Bilinear interpolation of the node heights at the points x (p,) × y (q,) → (q, p)."""
        h = self.grid.to_map(np.asarray(heights_by_node, dtype=float))
        fx, ix = _cell(x, self.grid.pitch_x, self.grid.nx)
        fy, iy = _cell(y, self.grid.pitch_y, self.grid.ny)
        rows = h[iy] * (1.0 - fy)[:, None] + h[iy + 1] * fy[:, None]
        return rows[:, ix] * (1.0 - fx) + rows[:, ix + 1] * fx

    def profile_blocks(self, heights_by_node: np.ndarray, layer: int) -> Iterator[ScanProfiles]:
        """The raw points of one scan, a block of profile lines at a time: true surface +
        noise, quantised, with dropouts.

        A block holds about :data:`POINTS_AT_ONCE` points, so a scan's temporaries stay
        block-sized (a bed takes ten points a node), and ends with a grid row's last
        profile, so each cell's points are summed in one block, in the order one array
        would. Each block draws its noise, then its dropouts; a scan of one block draws
        exactly as one array would.
        """
        if layer < 0:
            raise ValueError(f"layer must be ≥ 0, got {layer}")
        c = self.config
        rng = np.random.default_rng([self.seed, layer, SCANNER_STREAM])
        x, y = self.point_positions()
        rows, lines = self._rows_of(y), max(1, POINTS_AT_ONCE // max(x.size, 1))
        first = 0
        while first < y.size:
            end = int(np.searchsorted(rows, rows[min(first + lines, y.size) - 1], side="right"))
            block, first = y[first:end], end
            z = self.true_surface(heights_by_node, x, block)
            z += rng.normal(0.0, 1.0, z.shape) * (c.noise_sigma_um * UM)
            if c.quantisation_um > 0:
                q = c.quantisation_um * UM
                z = np.round(z / q) * q
            z[rng.random(z.shape) < c.dropout_probability] = np.nan
            yield ScanProfiles(x=x, y=block, z=z)

    def profiles(self, heights_by_node: np.ndarray, layer: int) -> ScanProfiles:
        """The raw points of one scan as one array (:meth:`profile_blocks` joined)."""
        blocks = list(self.profile_blocks(heights_by_node, layer))
        return ScanProfiles(
            x=blocks[0].x,
            y=np.concatenate([b.y for b in blocks]),
            z=np.concatenate([b.z for b in blocks]),
        )

    def resample(self, blocks: Iterable[ScanProfiles]) -> np.ndarray:
        """Grid heights by node: mean of the valid points per cell, empty cells filled.

        A block's profile lines lie on a band of grid rows, so its points are counted into
        that band of the sums only.
        """
        g = self.grid
        count, total = np.zeros(g.n), np.zeros(g.n)
        for scan in blocks:
            ix = np.minimum((scan.x / g.pitch_x).astype(np.int64), g.nx - 1)
            iy = self._rows_of(scan.y)
            if iy.size == 0:
                continue
            first, rows = iy.min(), iy.max() - iy.min() + 1
            cell = ((iy - first)[:, None] * g.nx + ix[None, :]).ravel()
            z = scan.z.ravel()
            valid = np.isfinite(z)
            band = slice(first * g.nx, (first + rows) * g.nx)
            count[band] += np.bincount(cell[valid], minlength=rows * g.nx)
            total[band] += np.bincount(cell[valid], z[valid], minlength=rows * g.nx)
        mean = np.divide(total, count, out=np.full(g.n, np.nan), where=count > 0)
        return fill_dropouts(g.to_map(mean)).ravel()

    def _rows_of(self, y: np.ndarray) -> np.ndarray:
        """The grid row of each profile line at ``y`` (mm)."""
        return np.minimum((y / self.grid.pitch_y).astype(np.int64), self.grid.ny - 1)

    def scan(self, heights_by_node: np.ndarray, layer: int) -> np.ndarray:
        """Measured heights (mm) by node of the true height map after printing ``layer``."""
        heights = np.asarray(heights_by_node, dtype=float)
        if heights.shape != (self.grid.n,):
            raise ValueError(f"heights must have shape ({self.grid.n},), got {heights.shape}")
        return self.resample(self.profile_blocks(heights, layer))


def _cell(pos: np.ndarray, pitch: float, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Left node and fraction for linear interpolation along an axis of ``n`` nodes
    ``pitch`` apart, extrapolating at the borders."""
    u = pos / pitch - 0.5
    left = np.clip(np.floor(u).astype(np.int64), 0, n - 2)
    return u - left, left


def fill_dropouts(image: np.ndarray) -> np.ndarray:
    """Fill NaN cells by normalised convolution with their 8 neighbours, growing inwards."""
    from scipy.ndimage import convolve

    image = image.copy()
    known = np.isfinite(image)
    if not known.any():
        raise RuntimeError("the scan has no valid point at all; cannot estimate heights")
    kernel = np.ones((3, 3))
    while not known.all():
        weight = convolve(known.astype(float), kernel, mode="constant")
        value = convolve(np.where(known, image, 0.0), kernel, mode="constant")
        grow = ~known & (weight > 0)
        image[grow] = value[grow] / weight[grow]
        known = known | grow
    return image
