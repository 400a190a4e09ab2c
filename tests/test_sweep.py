"""Matrix-free layer operators (:mod:`inkjet.model.sweep`): what the controllers' speed rests on.

* A forward sweep is 𝒜 h + ℬ u of the exactly lifted model, the adjoint sweep is
  (𝒜ᵀ λ, ℬᵀ λ), on non-square grids, both path types and several flow radii.
* The adjoint is the forward sweep's exact transpose, on any band of rows and on a tile with
  edges on all four sides (dot-product test).
* A sweep conserves mass: what the heights gain is the droplets' volume.
* A band or tile widened by the halo :func:`measure_halos` finds answers for its own nodes
  as the whole grid does, to the documented tolerance, each sweep with its own halo; a
  narrower one does not (the cut tests across y and across x measure something real).
* The vectorised interior path gives the general path's bits for any lane count, and so
  do the edge steps (clipped stencil and window) on tiles of any size; lane
  storage is aligned and swept in place, volumes and ℬᵀλ of any memory layout move alike,
  and the kernels take the storage's column origin and width apart from the grid's; all of
  it in float32 as in float64, and float32 sweeps are float64's to single precision.
"""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest
from inkjet.model import sweep as sweep_module
from inkjet.model.droplet import PICOLITRE_MM3, Footprints, gaussian_stencil, place
from inkjet.model.flow import FlowModel, LiftedModel, lift
from inkjet.model.grid import Grid
from inkjet.model.halo import HALO_TOLERANCE, measure_halos
from inkjet.model.path import printing_path
from inkjet.model.sweep import (
    ALIGNMENT,
    LANE_WIDTH,
    PRECISIONS,
    Droplets,
    Sweep,
    lane_storage,
)
from inkjet.model.tiles import Halo, Tile

K = 0.1
STENCIL = gaussian_stencil(0.45, 2)
SCALE = PICOLITRE_MM3 / 0.125**2
SHAPES = [(9, 6), (6, 11), (13, 13)]
PATHS = ["raster", "serpentine"]


def sweep_on(kind: str, k: float = K, radius: int = 1, factor: float = 1.0, dtype: str = "float64"):
    def make(grid: Grid, tile: Tile) -> Sweep:
        path = printing_path(kind, grid)
        droplets = Droplets.uniform(STENCIL, path, factor)
        return Sweep(tile, path, k, radius, droplets, SCALE, PRECISIONS[dtype])

    return make


@cache
def exact(nx: int, ny: int, kind: str, radius: int) -> LiftedModel:
    grid = Grid(nx, ny)
    path = printing_path(kind, grid)
    return lift(FlowModel(grid, path, K, radius), place(grid, path, STENCIL), 0.0)


def lanes(grid: Grid, seed: int, count: int = 3) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return rng.uniform(0.0, 0.1, (grid.n, count)), rng.uniform(0.0, 900.0, (grid.n, count))


@pytest.mark.parametrize("radius", [0, 1, 2])
@pytest.mark.parametrize("kind", PATHS)
@pytest.mark.parametrize("shape", SHAPES)
def test_sweeps_are_the_exact_lifted_model(shape: tuple[int, int], kind: str, radius: int) -> None:
    grid = Grid(*shape)
    sweep = sweep_on(kind, radius=radius)(grid, Tile.whole(grid))
    model = exact(*shape, kind, radius)
    h, u = lanes(grid, 1)
    forward = sweep.forward(h, u)
    expected = model.A @ h + model.B @ u
    np.testing.assert_allclose(forward, expected, rtol=0, atol=1e-12 * np.abs(expected).max())
    a, b = sweep.adjoint(h)
    np.testing.assert_allclose(a, model.A.T @ h, rtol=0, atol=1e-12 * np.abs(h).max())
    bt = model.B.T @ h
    np.testing.assert_allclose(b, bt, rtol=0, atol=1e-12 * np.abs(bt).max())


@pytest.mark.parametrize("kind", PATHS)
@pytest.mark.parametrize(
    "box", [(0, 13, 0, 11), (3, 6, 0, 11), (9, 4, 0, 11), (3, 6, 2, 7), (0, 9, 4, 7)]
)
def test_adjoint_is_the_transpose_on_any_tile(kind: str, box: tuple[int, int, int, int]) -> None:
    """Bands of full rows, a tile with edges on all four sides, one at the grid's corner."""
    grid = Grid(11, 13)
    tile = Tile(grid, *box)
    sweep = sweep_on(kind, radius=1, factor=1.07)(grid, tile)
    rng = np.random.default_rng(4)
    h, u, prices = (rng.standard_normal((tile.n, 2)) for _ in range(3))
    a, b = sweep.adjoint(prices)
    left = np.sum(sweep.forward(h, u) * prices, axis=0)
    right = np.sum(h * a, axis=0) + np.sum(u * b, axis=0)
    np.testing.assert_allclose(left, right, rtol=1e-12)


@pytest.mark.parametrize("kind", PATHS)
def test_a_sweep_conserves_mass(kind: str) -> None:
    grid = Grid(10, 7)
    factor = 0.93
    sweep = sweep_on(kind, factor=factor)(grid, Tile.whole(grid))
    h, u = lanes(grid, 2)
    after = sweep.forward(h, u)
    gained = (after - h).sum(axis=0) * grid.cell_area
    np.testing.assert_allclose(gained, u.sum(axis=0) * factor * PICOLITRE_MM3, rtol=1e-12)


def test_droplets_follow_their_centres_and_stencils() -> None:
    """Per-droplet stencils and moved centres print as place() puts them on the grid."""
    grid = Grid(8, 9)
    path = printing_path("serpentine", grid)
    rng = np.random.default_rng(3)
    stencils = rng.uniform(0.1, 1.0, (grid.n, 5, 5))
    centres = np.clip(path + rng.integers(-2, 3, grid.n), 0, grid.n - 1)
    factors = rng.uniform(0.8, 1.2, grid.n)
    droplets = Droplets(stencils, np.arange(grid.n), centres, factors)
    sweep = Sweep(Tile.whole(grid), path, K, 1, droplets, SCALE)
    footprints = place(grid, centres, stencils)
    footprints = Footprints(footprints.nodes, footprints.heights * factors[:, None])
    h, u = lanes(grid, 5, 1)
    expected = FlowModel(grid, path, K, 1).print_layer(h[:, 0], footprints, u[path, 0])
    np.testing.assert_allclose(sweep.forward(h, u)[:, 0], expected, rtol=1e-12)


@pytest.mark.parametrize(("kind", "k"), [("raster", 0.1), ("serpentine", 0.1), ("raster", 0.25)])
def test_a_band_with_the_halo_answers_for_its_rows(kind: str, k: float) -> None:
    grid = Grid(37, 320)
    make = sweep_on(kind, k)
    halo = measure_halos(make, grid).union
    assert 10 < min(halo.y_minus, halo.y_plus) <= max(halo.y_minus, halo.y_plus) < 120
    whole = make(grid, Tile.whole(grid))
    h, u = lanes(grid, 6, 2)
    forward, (a, b) = whole.forward(h, u), whole.adjoint(h)
    first, last = 140, 169
    narrow = Halo(halo.y_minus // 3, halo.y_plus // 3, 0, 0)
    for width, close in ((halo, True), (narrow, False)):
        band = Tile.around(grid, (0, grid.nx - 1), (first, last), width)
        part = make(grid, band)
        own = slice((first - band.row0) * grid.nx, (last + 1 - band.row0) * grid.nx)
        rows = slice(first * grid.nx, (last + 1) * grid.nx)
        mine = band.nodes
        errors = [
            np.abs(part.forward(h[mine], u[mine])[own] - forward[rows]).max()
            / np.abs(forward).max(),
            *(
                np.abs(p[own] - w[rows]).max() / np.abs(w).max()
                for p, w in zip(part.adjoint(h[mine]), (a, b), strict=True)
            ),
        ]
        assert bool(max(errors) <= 10 * HALO_TOLERANCE) is close, errors


def test_a_short_grid_gets_every_row_as_halo() -> None:
    """Where the probe is too short to show the decay, the halo is the grid's extent."""
    grid = Grid(20, 12)
    halos = measure_halos(sweep_on("raster"), grid)
    assert halos.forward.y_minus == grid.ny and halos.forward.x_minus == grid.nx


@pytest.mark.parametrize("k", [0.1, 0.25])
def test_the_halo_across_x_follows_the_nozzle(k: float) -> None:
    """Raster carries liquid on along +x, so the forward sweep needs more columns toward −x
    and the adjoint, which runs the path backwards, toward +x; serpentine alternates, so
    both sides need about the same."""
    grid = Grid(300, 300)
    raster = measure_halos(sweep_on("raster", k), grid)
    assert raster.forward.x_minus > 1.5 * raster.forward.x_plus > 10
    assert raster.adjoint.x_plus > 1.5 * raster.adjoint.x_minus > 10
    assert raster.forward.y_minus > 5 * raster.forward.y_plus
    assert raster.adjoint.y_plus > 5 * raster.adjoint.y_minus
    serpentine = measure_halos(sweep_on("serpentine", k), grid)
    for halo in (serpentine.forward, serpentine.adjoint):
        assert abs(halo.x_minus - halo.x_plus) <= 2 and halo.x_minus > 10


@pytest.mark.parametrize(("kind", "k"), [("raster", 0.1), ("serpentine", 0.1), ("raster", 0.25)])
def test_a_tile_with_the_halo_answers_for_its_nodes(kind: str, k: float) -> None:
    """Cut on all four sides: each sweep with its own halo matches the whole grid; with a
    third of the halo across x (full across y) it does not."""
    grid = Grid(200, 190)
    make = sweep_on(kind, k)
    halos = measure_halos(make, grid)
    whole = make(grid, Tile.whole(grid))
    h, u = lanes(grid, 9, 2)
    forward, (a, b) = whole.forward(h, u), whole.adjoint(h)
    box = (80, 119), (70, 109)
    own = Tile(grid, box[1][0], 40, box[0][0], 40).nodes
    for sweep, halo in (("forward", halos.forward), ("adjoint", halos.adjoint)):
        narrow = Halo(halo.y_minus, halo.y_plus, halo.x_minus // 3, halo.x_plus // 3)
        for width, close in ((halo, True), (narrow, False)):
            tile = Tile.around(grid, *box, width)
            assert tile.n < grid.n and tile.cols < grid.nx and tile.rows < grid.ny
            part, mine, at = make(grid, tile), tile.nodes, tile.local(own)
            if sweep == "forward":
                pairs = [(part.forward(h[mine], u[mine]), forward)]
            else:
                pairs = list(zip(part.adjoint(h[mine]), (a, b), strict=True))
            errors = [np.abs(p[at] - w[own]).max() / np.abs(w).max() for p, w in pairs]
            assert bool(max(errors) <= 10 * HALO_TOLERANCE) is close, (sweep, errors)


@pytest.mark.parametrize("dtype", PRECISIONS)
@pytest.mark.parametrize("box", [(3, 8, 0, 12), (3, 8, 2, 7)])
@pytest.mark.parametrize("count", range(1, 10))
def test_the_fast_path_is_the_general_path_bit_for_bit(
    count: int, box: tuple[int, int, int, int], dtype: str
) -> None:
    """Interior steps skip bounds checks and unroll the 3 × 3 flow; any lane count, in blocks;
    on a band (edges above and below and at the grid's border) and on a tile (four edges)."""
    grid = Grid(12, 14)
    tile = Tile(grid, *box)
    sweep = sweep_on("serpentine", factor=1.07, dtype=dtype)(grid, tile)
    rng = np.random.default_rng(count)
    h, u, prices = (rng.standard_normal((tile.n, count)) for _ in range(3))
    np.testing.assert_array_equal(sweep.forward(h, u), sweep.forward(h, u, general=True))
    for fast, general in zip(
        sweep.adjoint(prices), sweep.adjoint(prices, general=True), strict=True
    ):
        np.testing.assert_array_equal(fast, general)
    a, b = sweep.adjoint(prices)
    left = np.sum(sweep.forward(h, u) * prices, axis=0)
    right = np.sum(h * a + u * b, axis=0)
    if dtype == "float64":
        np.testing.assert_allclose(left, right, rtol=1e-12)
    else:  # to single precision of the terms' size (the sums cancel)
        size = np.sum(np.abs(h * a) + np.abs(u * b), axis=0)
        np.testing.assert_allclose(left, right, rtol=0, atol=float(1e-5 * size.max()))


def bits(values: np.ndarray) -> np.ndarray:
    """The float64s' bit patterns: −0.0 and +0.0 apart, as a sign of zero would come out."""
    return np.ascontiguousarray(values).view(np.uint64)


@pytest.mark.parametrize("dtype", PRECISIONS)
@pytest.mark.parametrize("kind", PATHS)
@pytest.mark.parametrize(
    "box",
    [
        (0, 14, 0, 12),  # the whole grid: its four edges and corners
        (3, 8, 2, 7),  # edges inside the grid on all four sides
        (5, 3, 4, 2),  # smaller than the stencil both ways
        (0, 1, 0, 12),  # one row: no window row above or below
        (6, 4, 11, 1),  # one column at the grid's edge
        (13, 1, 11, 1),  # one node, the grid's last
    ],
)
def test_edge_steps_are_the_general_path_bit_for_bit(
    kind: str, box: tuple[int, int, int, int], dtype: str
) -> None:
    """Steps within 2 of the tile's border clip the held stencil and 3 × 3 window: both
    directions give the general path's bits, signed zeros included, with a K per link of
    an anisotropic grid (a wrong link shows), in one block of lanes and in two."""
    from inkjet.model.flow import link_flowability

    grid = Grid(12, 14, 0.0423, 0.0847)
    tile = Tile(grid, *box)
    path = printing_path(kind, grid)
    rng = np.random.default_rng(sum(box))
    k = link_flowability(grid, rng.uniform(0.02, 0.12, grid.n_links))
    droplets = Droplets.uniform(STENCIL, path, 1.07)
    sweep = Sweep(tile, path, k, 1, droplets, SCALE, PRECISIONS[dtype])
    kinds = set(sweep.kind.tolist())
    assert sweep_module.EDGE in kinds and sweep_module.GENERAL not in kinds
    assert (sweep_module.INNER in kinds) is (min(tile.rows, tile.cols) >= 5)
    for count, dense in ((5, 1.0), (9, 1.0), (5, 0.1)):
        # sparse: mostly zeros of either sign (0.0 · a negative draw is −0.0), which a sum
        # that skipped a term or added one zero too many would flip
        h, u, prices = (
            rng.standard_normal((tile.n, count)) * (rng.random((tile.n, count)) < dense)
            for _ in range(3)
        )
        fast, general = sweep.forward(h, u), sweep.forward(h, u, general=True)
        np.testing.assert_array_equal(bits(fast), bits(general))
        for fast, general in zip(
            sweep.adjoint(prices), sweep.adjoint(prices, general=True), strict=True
        ):
            np.testing.assert_array_equal(bits(fast), bits(general))


def test_moved_droplets_take_the_general_paths_bits() -> None:
    """Steps whose droplet lands off the nozzle are not inner (their stencil is not centred
    on the flow window): unrolled or range-tested, they give the general path's bits."""
    grid = Grid(12, 14)
    path = printing_path("serpentine", grid)
    rng = np.random.default_rng(11)
    centres = np.where(rng.random(grid.n) < 0.5, path, np.clip(path + 1, 0, grid.n - 1))
    droplets = Droplets(STENCIL[None], np.zeros(grid.n, dtype=np.int64), centres, np.ones(grid.n))
    sweep = Sweep(Tile(grid, 3, 8, 2, 7), path, K, 1, droplets, SCALE)
    assert 0 < (sweep.kind == sweep_module.INNER).sum() < sweep.kind.size
    h, u, prices = (rng.standard_normal((sweep.tile.n, 5)) for _ in range(3))
    np.testing.assert_array_equal(sweep.forward(h, u), sweep.forward(h, u, general=True))
    for fast, general in zip(
        sweep.adjoint(prices), sweep.adjoint(prices, general=True), strict=True
    ):
        np.testing.assert_array_equal(fast, general)


@pytest.mark.parametrize("dtype", PRECISIONS)
@pytest.mark.parametrize("count", [1, 5, 7, 8, 9])
def test_lane_storage_is_swept_in_place(count: int, dtype: str) -> None:
    """Lanes from lane_storage of the sweep's dtype are overwritten without a copy, with the
    values a sweep into a new array gives (float64 either way)."""
    grid = Grid(9, 10)
    sweep = sweep_on("raster", dtype=dtype)(grid, Tile.whole(grid))
    h, u = lanes(grid, 8, count)
    expected_forward, (expected_a, expected_b) = sweep.forward(h, u), sweep.adjoint(h)
    assert expected_forward.dtype == expected_a.dtype == expected_b.dtype == np.float64
    state = lane_storage(grid.n, count, PRECISIONS[dtype])
    state[:] = h
    assert sweep.forward(state, u, overwrite=True) is state
    np.testing.assert_array_equal(state, expected_forward)
    state[:] = h
    out = np.full((grid.n, count), np.nan)
    a, b = sweep.adjoint(state, overwrite=True, out=out)
    assert a is state and b is out
    np.testing.assert_array_equal(a, expected_a)
    np.testing.assert_array_equal(b, expected_b)
    plain = h.copy()  # not lane storage: copied in and back
    assert sweep.forward(plain, u, overwrite=True) is plain
    np.testing.assert_array_equal(plain, expected_forward)
    other = "float32" if dtype == "float64" else "float64"
    foreign = lane_storage(grid.n, count, PRECISIONS[other])  # another dtype's: copied too
    foreign[:] = h
    start = foreign.astype(np.float64)
    assert sweep.forward(foreign, u, overwrite=True) is foreign
    np.testing.assert_array_equal(foreign, sweep.forward(start, u).astype(other))


@pytest.mark.parametrize("count", [1, 5, 9])
def test_volumes_and_adjoint_rows_of_any_layout(count: int) -> None:
    """A C-contiguous array's lanes move in masked vector moves, any other's lane by lane:
    the same values either way, nothing written past a row's lanes."""
    grid = Grid(9, 10)
    sweep = sweep_on("serpentine", factor=1.07)(grid, Tile.whole(grid))
    h, u = lanes(grid, 10, count)
    np.testing.assert_array_equal(sweep.forward(h, np.asfortranarray(u)), sweep.forward(h, u))
    wide = np.full((grid.n, count + 2), np.nan)
    _, b = sweep.adjoint(h, out=wide[:, 1 : count + 1])
    np.testing.assert_array_equal(b, sweep.adjoint(h)[1])
    assert np.isnan(wide[:, [0, -1]]).all()


@pytest.mark.parametrize("dtype", PRECISIONS)
@pytest.mark.parametrize("count", [1, 5, 9])
def test_lane_storage_is_aligned_and_recognised(count: int, dtype: str) -> None:
    """Blocks start at cache lines; a look-alike slice of a plain array is copied, not swept."""
    state = lane_storage(11, count, PRECISIONS[dtype])
    item = PRECISIONS[dtype].itemsize
    assert state.ctypes.data % ALIGNMENT == 0 and state.strides[1] == item
    assert state.strides[0] == -(-count // LANE_WIDTH) * LANE_WIDTH * item
    plain = np.zeros((11, state.strides[0] // item), dtype=dtype)[:, :count]
    assert sweep_module._storage_of(state) is not None
    assert sweep_module._storage_of(plain) is None


def test_the_kernels_take_the_column_origin_apart_from_the_grid() -> None:
    """A band stored from column 3 of a wider grid, with the same links, droplets and weights,
    sweeps as the band itself (its numbers shifted by 3 columns) bit for bit."""
    grid = Grid(9, 12)
    band = Tile.of_rows(grid, 2, 7)
    sweep = sweep_on("serpentine", factor=1.07)(grid, band)
    args = list(sweep._args())
    assert args[2:4] == [0, grid.nx]  # col0, cols
    args[2] = 3
    for at in (5, 8):  # nozzle_x, centre_x: global columns
        args[at] = args[at] + 3
    rng = np.random.default_rng(9)
    h, u, prices = (rng.standard_normal((band.n, 6)) for _ in range(3))
    state = lane_storage(band.n, 6)
    state[:] = h
    sweep_module._sweep(sweep_module._storage_of(state), state[:0], u, False, False, *args)
    np.testing.assert_array_equal(state, sweep.forward(h, u))
    state[:] = prices
    out = np.zeros_like(prices)
    sweep_module._sweep(sweep_module._storage_of(state), out, u[:0], True, False, *args)
    a, b = sweep.adjoint(prices)
    np.testing.assert_array_equal(state, a)
    np.testing.assert_array_equal(out, b)


@pytest.mark.parametrize("kind", ["raster", "serpentine"])
def test_a_tiles_steps_are_found_chunk_by_chunk_as_in_one_pass(kind: str) -> None:
    grid = Grid(23, 17, 0.1)
    path = printing_path(kind, grid)
    tile = Tile(grid, 4, 9, 6, 11)
    whole = np.flatnonzero(tile.contains(path))
    for chunk in (1, 7, 64, grid.n, 10 * grid.n):
        np.testing.assert_array_equal(sweep_module._steps_in(tile, path, chunk), whole)


def test_link_flowability_weights_each_axis_by_the_pitches() -> None:
    from inkjet.model.flow import link_flowability

    grid = Grid(5, 4, 0.0423, 0.0847)
    k = link_flowability(grid, 0.1)
    along_x = np.arange(grid.n_links) < grid.n_horizontal_links
    expected = 0.1 * np.where(along_x, grid.pitch_y / grid.pitch_x, grid.pitch_x / grid.pitch_y)
    np.testing.assert_array_equal(k, expected)
    per_link = np.linspace(0.01, 0.1, grid.n_links)
    np.testing.assert_array_equal(
        link_flowability(grid, per_link),
        per_link * np.where(along_x, grid.pitch_y / grid.pitch_x, grid.pitch_x / grid.pitch_y),
    )


@pytest.mark.parametrize("kind", PATHS)
@pytest.mark.parametrize("box", [(0, 13, 0, 11), (3, 6, 2, 7)])
def test_float32_sweeps_are_the_float64_ones_to_single_precision(
    kind: str, box: tuple[int, int, int, int]
) -> None:
    """A float32 sweep rounds each of a node's few dozen updates to 24 bits: its lanes stay
    within a few units of 2⁻²⁴ of the float64 sweep's (relative to the largest), its adjoint
    is its transpose to the same, and it keeps the droplets' mass as closely."""
    grid = Grid(11, 13)
    tile = Tile(grid, *box)
    single = sweep_on(kind, factor=1.07, dtype="float32")(grid, tile)
    double = sweep_on(kind, factor=1.07)(grid, tile)
    assert single.stencils.dtype == single.kh.dtype == np.float32
    h, u = lanes(Grid(tile.cols, tile.rows), 3, 5)
    unit = 2.0**-24
    forward = double.forward(h, u)
    np.testing.assert_allclose(
        single.forward(h, u), forward, rtol=0, atol=64 * unit * np.abs(forward).max()
    )
    for one, other in zip(single.adjoint(h), double.adjoint(h), strict=True):
        np.testing.assert_allclose(one, other, rtol=0, atol=64 * unit * np.abs(other).max())
    error = np.abs(single.forward(h, u) - forward).max() / np.abs(forward).max()
    assert error > unit / 4  # it did run in float32
    if box == (0, 13, 0, 11):  # the whole grid keeps every droplet's volume
        gained = (single.forward(h, u) - h).sum(axis=0) * grid.cell_area
        expected = u.sum(axis=0) * 1.07 * PICOLITRE_MM3
        np.testing.assert_allclose(gained, expected, rtol=64 * unit * h.size)


def test_a_sweeps_coefficients_must_be_of_its_storages_dtype() -> None:
    """The kernel reads float32 storage with float32 coefficients only, and says which
    argument is of the wrong dtype."""
    from inkjet import _kernels

    grid = Grid(9, 10)
    sweep = sweep_on("raster")(grid, Tile.whole(grid))  # float64 coefficients
    storage = lane_storage(grid.n, 8, PRECISIONS["float32"])
    volumes = np.zeros((grid.n, 5))
    with pytest.raises(TypeError, match="stencils must be of dtype float32"):
        _kernels.sweep(storage, storage[:0], volumes, False, False, *sweep._args())
