"""Droplet footprints: the height increase B_k a droplet of unit volume causes (paper Fig. 4).

A droplet *stencil* is an odd square array of volume fractions centred on the node where the
nozzle fires; it sums to one. Placed on the grid it becomes the column B_k of heights per
unit volume. Near the grid edge the stencil is clipped and renormalised, so every droplet
puts all of its volume on the grid (column sums of B stay equal to the droplet volume).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from inkjet.model.grid import Grid, PitchMM, nodes_per_mean_pitch, per_axis

PICOLITRE_MM3 = 1e-6
"""Droplet volumes are in picolitres; heights are in mm; 1 pL = 1e-6 mm³."""


def gaussian_stencil(
    sigma: float | tuple[float, float], radius: int, offset: tuple[float, float] = (0.0, 0.0)
) -> np.ndarray:
    """A (2r+1)² stencil of a Gaussian spot of width ``sigma`` (in nodes), centred at ``offset``.

    ``sigma`` is one width or (along x, along y). Each cell gets the Gaussian's integral
    over the cell (via erf), so narrow spots stay exact.
    """
    from scipy.special import erf

    sigma_x, sigma_y = per_axis(sigma)
    edges = np.arange(-radius, radius + 2) - 0.5

    def cell_mass(shift: float, width: float) -> np.ndarray:
        cdf = 0.5 * (1.0 + erf((edges - shift) / (np.sqrt(2.0) * width)))
        return np.diff(cdf)

    stencil = np.outer(cell_mass(offset[1], sigma_y), cell_mass(offset[0], sigma_x))
    return stencil / stencil.sum()


def spot_stencil(width: float | tuple[float, float], pitch: PitchMM, radius: int) -> np.ndarray:
    """:func:`gaussian_stencil` of a spot ``width`` mean pitches wide (one σ, or (x, y)) on
    a grid of ``pitch``: round in mm, so it covers more nodes along the finer axis."""
    width_x, width_y = per_axis(width)
    across, down = nodes_per_mean_pitch(pitch)
    return gaussian_stencil((width_x * across, width_y * down), radius)


@dataclass(frozen=True)
class Footprints:
    """Placed droplets: for droplet m, ``nodes[m]`` receive ``heights[m]`` mm per pL (−1 pads)."""

    nodes: np.ndarray  # (m, s) int, -1 where the stencil fell off the grid
    heights: np.ndarray  # (m, s) float, mm of height per pL of droplet volume

    def column(self, m: int) -> tuple[np.ndarray, np.ndarray]:
        keep = self.nodes[m] >= 0
        return self.nodes[m][keep], self.heights[m][keep]


def place(grid: Grid, centres: np.ndarray, stencils: np.ndarray) -> Footprints:
    """Place one stencil per droplet centred on node ``centres[m]``.

    ``stencils`` is (m, S, S) or a single (S, S) shared by all droplets.
    """
    centres = np.asarray(centres)
    m = centres.size
    stencils = np.asarray(stencils, dtype=float)
    if stencils.ndim == 2:
        stencils = np.broadcast_to(stencils, (m, *stencils.shape))
    size = stencils.shape[-1]
    radius = size // 2
    dy, dx = np.meshgrid(
        np.arange(-radius, radius + 1), np.arange(-radius, radius + 1), indexing="ij"
    )
    cx, cy = grid.coords(centres)
    x = cx[:, None] + dx.ravel()[None, :]
    y = cy[:, None] + dy.ravel()[None, :]
    inside = (x >= 0) & (x < grid.nx) & (y >= 0) & (y < grid.ny)
    weights = stencils.reshape(m, -1) * inside
    weights = weights / weights.sum(axis=1, keepdims=True)
    nodes = np.where(inside, y * grid.nx + x, -1)
    heights = weights * (PICOLITRE_MM3 / grid.cell_area)
    return Footprints(nodes=nodes, heights=heights)
