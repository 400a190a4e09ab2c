"""The tiling of the regions into one rectangle per worker (:mod:`inkjet.model.tiling`).

* The picker's tiling has the smallest largest tile with its halo of every tiling that fits
  the workers and the region grid, checked against the tiles the exchange plan builds;
  for a square, a wide and a short grid, a prime worker count and more workers than regions.
* Forced tilings that cannot work are refused, naming the figure and the limit: more tiles
  than regions, a tile narrower than its halo.
"""

from __future__ import annotations

import pytest
from inkjet.model.grid import Grid
from inkjet.model.regions import partition
from inkjet.model.tiles import Halo
from inkjet.model.tiling import RegionGrid, Tiling, count_refusal, deal, pick_tiling, tiling_refusal
from inkjet.mpc.exchange import share_tile

HALO = Halo(31, 31, 22, 22)  # the union of both sweeps' at K = 0.1, raster


def region_grid(nx: int, ny: int, px: int, py: int) -> RegionGrid:
    return RegionGrid.of(Grid(nx, ny), px, py)


def largest_built(regions: RegionGrid, tiling: Tiling, halo: Halo) -> int:
    """The largest tile with its halo as the exchange plan builds it, from the regions."""
    parts = partition(regions.grid, regions.px, regions.py)
    return max(
        share_tile(regions.grid, [parts[j] for j in tile], halo).n for tile in regions.tiles(tiling)
    )


@pytest.mark.parametrize(
    ("shape", "regions", "workers", "expected"),
    [
        ((1000, 1000), (8, 8), 4, Tiling(2, 2)),
        ((4000, 500), (16, 4), 4, Tiling(4, 1)),
        ((500, 4000), (4, 16), 4, Tiling(1, 4)),
        ((1000, 1000), (8, 8), 7, None),  # prime: fewer tiles than workers
        ((600, 600), (3, 3), 20, Tiling(3, 3)),  # no more tiles than regions
        ((12, 12), (2, 2), 4, Tiling(2, 2)),  # the halo spans the grid: smallest own tiles
    ],
)
def test_the_picker_takes_the_smallest_largest_tile_with_its_halo(
    shape: tuple[int, int], regions: tuple[int, int], workers: int, expected: Tiling | None
) -> None:
    grid = region_grid(*shape, *regions)
    halo = HALO if min(shape) > 100 else Halo.uniform(max(shape))
    picked = pick_tiling(grid, workers, halo)
    assert picked.count <= workers and picked.tx <= grid.px and picked.ty <= grid.py
    every = [
        Tiling(tx, ty)
        for tx in range(1, grid.px + 1)
        for ty in range(1, grid.py + 1)
        if tx * ty <= workers
    ]
    best = min(largest_built(grid, t, halo) for t in every)
    assert grid.largest(picked, halo)[0] == largest_built(grid, picked, halo) == best
    if expected is not None:
        assert picked == expected


def test_the_tray_with_128_workers_is_cut_both_ways() -> None:
    """11,575 × 4,606 nodes: 16 × 8 tiles of 724 × 576 nodes, far below a band of full rows."""
    grid = region_grid(11575, 4606, 32, 16)
    picked = pick_tiling(grid, 128, HALO)
    assert picked == Tiling(16, 8)
    with_halo, own = grid.largest(picked, HALO)
    assert (with_halo, own) == ((724 + 44) * (576 + 62), 724 * 576)
    assert with_halo < 0.5 * grid.largest(Tiling(1, 16), HALO)[0]


def test_tiles_are_rectangles_of_whole_regions_dealt_in_runs() -> None:
    grid = region_grid(30, 30, 3, 3)
    assert grid.tiles(Tiling(2, 1)) == [[0, 1, 3, 4, 6, 7], [2, 5, 8]]
    assert grid.tiles(Tiling(3, 3)) == [[r] for r in range(9)]
    assert deal(grid.tiles(Tiling(3, 1)), 2) == [[0, 1, 3, 4, 6, 7], [2, 5, 8]]
    assert deal(grid.tiles(Tiling(3, 1)), 5) == grid.tiles(Tiling(3, 1))


def test_more_tiles_than_regions_are_refused_naming_both() -> None:
    reason = count_refusal(Tiling(4, 2), 3, 3)
    assert "controller.tiles [4, 2]" in reason and "3 × 3 regions" in reason
    assert "at most 3 across and 3 down" in reason
    assert count_refusal(Tiling(3, 3), 3, 3) == ""
    assert "at least 1 × 1" in count_refusal(Tiling(0, 1), 3, 3)


def test_a_tile_narrower_than_its_halo_is_refused_with_the_tiling_that_fits() -> None:
    grid = region_grid(200, 300, 10, 10)  # regions 20 columns wide, 30 rows tall
    assert tiling_refusal(grid, Tiling(4, 4), HALO) == ""
    across = tiling_refusal(grid, Tiling(10, 1), HALO)
    assert "smallest tile is 20 columns wide" in across and "halo of 22" in across
    assert "at most tx = 5 fits" in across
    down = tiling_refusal(grid, Tiling(1, 10), HALO)
    assert "smallest tile is 30 rows tall" in down and "halo of 31" in down
    assert "at most ty = 5 fits" in down
    assert "more tiles than" in tiling_refusal(grid, Tiling(11, 1), HALO)
