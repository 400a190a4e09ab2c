"""The halo a tile needs on each side, for each sweep, measured by a cut test.

A tile's sweeps close the links that leave it and drop the droplet shares landing outside
it, so near its edges they differ from the whole grid's. What crosses an edge shrinks
geometrically with the distance from it (by about 0.35 per row at K = 0.1), but not alike
on every side: the nozzle moves along the path, so the forward sweep carries liquid on in
the path's direction and the adjoint carries prices back. The cut test measures each side:
a probe grid of the job's settings is cut in two, across y and then across x, each half is
swept alone with fixed uneven inputs, and the lines from the cut up to where a half differs
from the whole probe by more than a tolerance are that half's halo past the cut. The half
before the cut (smaller y or x) shows the reach a tile needs past its +y (+x) edge, the half
after it past its −y (−x) edge.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace

import numpy as np

from inkjet.model.grid import Grid
from inkjet.model.sweep import Sweep
from inkjet.model.tiles import Halo, Halos, Tile

HALO_TOLERANCE = 1e-9
"""What a tile may miss at the nodes it answers for, relative to the largest value.

Set from the accuracy a cluster's solve must keep (docs/model.md, "How far a halo
reaches"): the heights printed on any tiling within 1e-8 mm of one process's. A tile's
error of τ per sweep moves the printed heights by about C τ h_layer with C ≤ 10 measured
(the T-shape, N = 1 to 5, square and tray pitch), so τ = 1e-9 keeps them within 3e-10 mm
at a 0.03 mm layer, 30 times inside the target, with halos a third shorter than at the
rounding noise (1e-15).
"""

PROBE_NORMAL, PROBE_ALONG = 256, 64
"""The probe's nodes across the cut (room for the decay on both halves) and along it."""

PROBE_SEED = 0x4A10
"""Seed of the probe's inputs, so every process measures the same halo."""

SweepOn = Callable[[Grid, Tile], Sweep]
"""Builds the job's sweep on a tile of another grid (the probe)."""


def measure_halos(sweep_on: SweepOn, grid: Grid, tolerance: float = HALO_TOLERANCE) -> Halos:
    """The fewest nodes a tile must reach past its own on each side, for each sweep.

    A side on which the probe is too short to show the decay gets the whole grid's extent.
    """
    (forward_y, adjoint_y), (forward_x, adjoint_x) = (
        _cut_test(sweep_on, grid, across_x, tolerance) for across_x in (False, True)
    )
    return Halos(Halo(*forward_y, *forward_x), Halo(*adjoint_y, *adjoint_x))


def _cut_test(
    sweep_on: SweepOn, grid: Grid, across_x: bool, tolerance: float
) -> list[tuple[int, int]]:
    """(minus, plus) reach of the forward and of the adjoint sweep across one cut.

    ``across_x``: the cut runs between two columns (else between two rows).
    """
    if across_x:  # the probe keeps the grid's pitches, which set each link's K
        probe = replace(grid, nx=min(grid.nx, PROBE_NORMAL), ny=min(grid.ny, PROBE_ALONG))
        extent, full = probe.nx, grid.nx
    else:
        probe = replace(grid, nx=min(grid.nx, PROBE_ALONG), ny=min(grid.ny, PROBE_NORMAL))
        extent, full = probe.ny, grid.ny
    cut = extent // 2
    if across_x:
        halves = Tile(probe, 0, probe.ny, 0, cut), Tile(probe, 0, probe.ny, cut, extent - cut)
    else:
        halves = Tile.of_rows(probe, 0, cut), Tile.of_rows(probe, cut, extent - cut)
    whole = sweep_on(probe, Tile.whole(probe))
    # Fixed uneven inputs (a constant λ would hide the adjoint's errors: 𝒜's columns sum
    # to one with or without the tile's edge), about zero and all positive: the flow across
    # an edge goes with the differences, the droplet shares dropped with the volumes.
    noise = np.random.default_rng(PROBE_SEED).uniform(-1.0, 1.0, (probe.n, 1))
    wave = np.hstack([noise, 1.0 + noise])
    zero = np.zeros_like(wave)
    lanes = np.hstack([wave, zero]), np.hstack([zero, wave[::-1]])
    reference = [whole.forward(*lanes), np.hstack(whole.adjoint(wave))]
    reach = [[0, 0], [0, 0]]  # [sweep][side]: forward, adjoint; minus, plus
    for side, half in zip((1, 0), halves, strict=True):
        part = sweep_on(probe, half)
        inside = half.nodes
        results = [
            part.forward(lanes[0][inside], lanes[1][inside]),
            np.hstack(part.adjoint(wave[inside])),
        ]
        for sweep, (mine, whole_grid) in enumerate(zip(results, reference, strict=True)):
            # each lane (𝒜 or ℬ, either way) relative to its own largest value
            error = np.abs(mine - whole_grid[inside]) / np.abs(whole_grid).max(axis=0)
            lines = error.max(axis=1).reshape(half.rows, half.cols).max(axis=0 if across_x else 1)
            from_cut = lines[::-1] if side == 1 else lines
            far = np.flatnonzero(from_cut > tolerance)
            needed = int(far.max()) + 1 if far.size else 0
            reach[sweep][side] = full if needed >= from_cut.size else needed
    return [(minus, plus) for minus, plus in reach]
