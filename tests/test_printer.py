"""Printer emulation: seeded draws, mass conservation, the noise-free limit, stability."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import synthetic_library
from inkjet.config import PrinterConfig
from inkjet.model.droplet import PICOLITRE_MM3, place
from inkjet.model.flow import FlowModel, UnstableFlowError, link_flowability
from inkjet.model.grid import Grid
from inkjet.model.library import DropletLibrary, DropletLibraryConfig
from inkjet.model.path import printing_path
from inkjet.plant import printer as printer_module
from inkjet.plant.printer import Printer
from pydantic import ValidationError

GRID = Grid(9, 7)
TRAY = Grid(9, 7, 0.0423, 0.0847)  # 600 × 300 dpi
PATH = printing_path("serpentine", GRID)
K = 0.15


def printer(
    lib: DropletLibrary | None = None,
    *,
    sigma: float = 0.25,
    seed: int = 11,
    factor: float = 1.2,
    grid: Grid = GRID,
) -> Printer:
    path = printing_path("serpentine", grid)
    k = link_flowability(grid, K)
    return Printer(
        grid, path, k, 1, lib or synthetic_library(), sigma, seed, flowability_factor=factor
    )


def volumes(seed: int, n: int = GRID.n) -> np.ndarray:
    return np.random.default_rng(seed).uniform(50.0, 150.0, n)


def test_draws_depend_only_on_seed_and_layer() -> None:
    a, b = printer(), printer()
    first = a.draws(3)
    a.print_layer(np.zeros(GRID.n), volumes(1), 3)  # printing does not consume the stream
    a.print_layer(np.zeros(GRID.n), volumes(2), 0)
    for other in (a.draws(3), b.draws(3)):
        np.testing.assert_array_equal(other.droplets, first.droplets)
        np.testing.assert_array_equal(other.offsets, first.offsets)
    assert not np.array_equal(a.draws(4).droplets, first.droplets)
    assert not np.array_equal(a.draws(4).offsets, first.offsets)
    assert not np.array_equal(printer(seed=12).draws(3).offsets, first.offsets)


def test_layer_result_does_not_depend_on_the_command_pattern() -> None:
    """From a flat start the plant is linear in u iff every pattern meets the same droplets."""
    p, zero = printer(), np.zeros(GRID.n)
    rng = np.random.default_rng(5)
    mask = rng.random(GRID.n) < 0.5
    ua, ub = volumes(1) * mask, volumes(2) * ~mask
    both = p.print_layer(zero, ua + ub, 2)
    np.testing.assert_allclose(
        both, p.print_layer(zero, ua, 2) + p.print_layer(zero, ub, 2), rtol=1e-12, atol=1e-18
    )
    np.testing.assert_allclose(
        p.print_layer(zero, 3 * ua, 2), 3 * p.print_layer(zero, ua, 2), rtol=1e-12, atol=1e-18
    )
    np.testing.assert_array_equal(printer().print_layer(zero, ua + ub, 2), both)
    assert not np.allclose(p.print_layer(zero, ua + ub, 1), both)


def test_draw_statistics() -> None:
    p = printer(synthetic_library(count=7), sigma=0.3, grid=Grid(30, 30))
    d = p.draws(0)
    assert d.offsets.std() == pytest.approx(0.3, rel=0.05)
    assert abs(d.offsets.mean()) < 0.02
    assert set(np.unique(d.droplets)) == set(range(7))


def test_placement_error_is_round_in_mm_on_a_pitch_per_axis() -> None:
    tray = Grid(30, 30, 0.0423, 0.0847)
    d = printer(synthetic_library(count=7), sigma=0.3, grid=tray).draws(0)
    mean_pitch = np.sqrt(tray.cell_area)
    spread_mm = d.offsets.std(axis=0) * [tray.pitch_x, tray.pitch_y]
    np.testing.assert_allclose(spread_mm, 0.3 * mean_pitch, rtol=0.06)


@pytest.mark.parametrize("grid", [GRID, TRAY], ids=["square", "tray"])
@pytest.mark.parametrize("measured", [False, True])
def test_mass_is_conserved(measured: bool, grid: Grid) -> None:
    """Σ Δh · p_x p_y is exactly the volume fired, on any pitch."""
    lib = DropletLibrary.synthetic(
        DropletLibraryConfig(count=20, volume_sigma=0.3),
        np.random.default_rng(0),
        grid.pitch_mm,
    )
    if measured:  # no widths: the printer shifts stencils by interpolation
        lib = DropletLibrary(lib.stencils, lib.volume_factors)
    p = printer(lib, sigma=0.9, grid=grid)  # large errors: many droplets clipped at the border
    h0 = np.random.default_rng(0).uniform(0.0, 0.05, grid.n)
    u = volumes(3)
    u[::5] = 0.0
    h1 = p.print_layer(h0, u, 1)
    factors = p.droplets(1).factors
    deposited = (h1 - h0).sum() * grid.cell_area
    expected = (u[PATH] * factors).sum() * PICOLITRE_MM3
    assert deposited == pytest.approx(expected, rel=1e-9)
    assert np.any(factors != 1.0) and h1.min() >= 0


def test_a_layer_printed_part_by_part_of_its_path_is_the_same_bits(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The emulation builds droplets and sweeps a part of the path at a time (memory); the
    path is one recursion, so the parts, run one after another, give the whole's bits."""
    p = printer(sigma=0.9)
    h0 = np.random.default_rng(0).uniform(0.0, 0.05, GRID.n)
    whole = p.print_layer(h0, volumes(3), 2)
    monkeypatch.setattr(printer_module, "STEPS_AT_ONCE", 5)  # 63 steps: 13 parts, the last short
    parts = p.print_layer(h0, volumes(3), 2)
    np.testing.assert_array_equal(parts, whole)
    assert not np.array_equal(whole, h0)


@pytest.mark.parametrize("grid", [GRID, TRAY], ids=["square", "tray"])
def test_noise_free_printer_is_the_model(grid: Grid) -> None:
    lib = DropletLibrary.synthetic(
        DropletLibraryConfig(volume_sigma=0.0, width_sigma=0.0),
        np.random.default_rng(0),
        grid.pitch_mm,
    )
    p = printer(lib, sigma=0.0, factor=1.0, grid=grid)
    h0 = np.random.default_rng(1).uniform(0.0, 0.03, grid.n)
    u = volumes(4)
    model = FlowModel(grid, PATH, link_flowability(grid, K), 1)
    expected = model.print_layer(h0, place(grid, PATH, lib.mean_stencil()), u[PATH])
    np.testing.assert_allclose(p.print_layer(h0, u, 0), expected, rtol=1e-12, atol=1e-15)


def test_placement_errors_move_the_droplets() -> None:
    grid = Grid(20, 20)
    p = printer(synthetic_library(count=30), sigma=0.4, grid=grid)
    droplets = p.droplets(0)
    footprints = place(grid, droplets.centres, droplets.stencils[droplets.stencil_of])
    d = p.draws(0)
    ix, iy = grid.coords(p.path)
    # Footprint centroids follow node + offset (up to the cell-integration bias) inside.
    fx, fy = grid.coords(np.where(footprints.nodes >= 0, footprints.nodes, 0))
    w = footprints.heights / footprints.heights.sum(axis=1, keepdims=True)
    cx, cy = (w * fx).sum(axis=1), (w * fy).sum(axis=1)
    inner = (ix >= 4) & (ix < 16) & (iy >= 4) & (iy < 16)
    np.testing.assert_allclose(cx[inner], (ix + d.offsets[:, 0])[inner], atol=0.03)
    np.testing.assert_allclose(cy[inner], (iy + d.offsets[:, 1])[inner], atol=0.03)
    # Some droplets land on another node than the path's.
    peak = footprints.nodes[np.arange(grid.n), footprints.heights.argmax(axis=1)]
    assert 0 < np.mean(peak != p.path) < 0.5


def test_negative_commands_print_nothing() -> None:
    p = printer()
    h0 = np.full(GRID.n, 0.02)
    np.testing.assert_allclose(p.print_layer(h0, -volumes(1), 0), h0, atol=1e-15)


def test_bad_inputs() -> None:
    p = printer()
    with pytest.raises(ValueError, match="shape"):
        p.print_layer(np.zeros(GRID.n), np.ones(GRID.n - 1), 0)
    with pytest.raises(ValueError, match="finite"):
        p.print_layer(np.full(GRID.n, np.nan), np.ones(GRID.n), 0)
    with pytest.raises(ValueError, match="layer"):
        p.draws(-1)


def test_unstable_plant_flowability_names_the_factor() -> None:
    with pytest.raises(UnstableFlowError, match="flowability_factor"):
        Printer(GRID, PATH, 0.24, 1, synthetic_library(count=3), 0.25, 0, flowability_factor=1.2)


def test_config() -> None:
    assert PrinterConfig().flowability_factor == 1.2
    with pytest.raises(ValidationError, match="flowability_factor must be > 0"):
        PrinterConfig(flowability_factor=0.0)
    with pytest.raises(ValidationError, match="extra"):
        PrinterConfig(seed=3)
    p = Printer.from_config(
        PrinterConfig(flowability_factor=1.5),
        grid=GRID,
        path=PATH,
        flowability=K,
        flow_radius=1,
        library=synthetic_library(count=3),
        placement_sigma=0.1,
        seed=2,
    )
    np.testing.assert_allclose(p.plant_flowability, K * 1.5)
