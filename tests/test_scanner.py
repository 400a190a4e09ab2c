"""Scanner emulation: geometry, ideal recovery, noise, quantisation, dropouts and seeding."""

from __future__ import annotations

import numpy as np
import pytest
from inkjet.config import ScannerConfig
from inkjet.model.grid import Grid
from inkjet.plant import scanner as scanner_module
from inkjet.plant.scanner import Scanner, fill_dropouts
from pydantic import ValidationError

GRID = Grid(40, 30)
IDEAL = {"noise_sigma_um": 0.0, "quantisation_um": 0.0, "dropout_probability": 0.0}


def scanner(grid: Grid = GRID, seed: int = 0, **kwargs) -> Scanner:
    return Scanner(grid, ScannerConfig(**kwargs), seed)


def node_xy(grid: Grid) -> tuple[np.ndarray, np.ndarray]:
    """Node positions (mm) at the cell centres."""
    ix, iy = grid.coords(np.arange(grid.n))
    return (ix + 0.5) * grid.pitch_x, (iy + 0.5) * grid.pitch_y


def block(grid: Grid, height: float = 0.03) -> np.ndarray:
    """A raised flat rectangle on a bare substrate."""
    ix, iy = grid.coords(np.arange(grid.n))
    return np.where((ix >= 8) & (ix < 32) & (iy >= 6) & (iy < 24), height, 0.0)


def test_geometry_one_profile_per_row_centred() -> None:
    x, y = scanner().point_positions()
    np.testing.assert_allclose(y, (np.arange(30) + 0.5) * GRID.pitch_y)
    assert x.min() > 0 and x.max() < 40 * GRID.pitch_x
    # The part (5 mm) is narrower than a profile (10 mm): 400 of the 800 points fall on it.
    assert x.size == 400
    np.testing.assert_allclose(np.diff(x), 10.0 / 800)


def test_wide_parts_are_covered_by_side_by_side_profiles() -> None:
    wide = Grid(100, 4)  # 12.5 mm: two 10 mm profiles, centred
    x, _ = scanner(wide).point_positions()
    assert x.size == 1000
    np.testing.assert_allclose(np.diff(x), 10.0 / 800)
    counts = np.bincount((x / wide.pitch_x).astype(int), minlength=100)
    assert counts.min() == counts.max() == 10
    h = np.full(wide.n, 0.04)
    np.testing.assert_allclose(scanner(wide, **IDEAL).scan(h, 0), h, atol=1e-15)


def test_geometry_follows_a_pitch_per_axis() -> None:
    tray = Grid(40, 30, 0.0423, 0.0847)  # 600 × 300 dpi: 1.69 × 2.54 mm
    x, y = scanner(tray).point_positions()
    np.testing.assert_allclose(y, (np.arange(30) + 0.5) * 0.0847)  # one profile per row
    assert x.min() > 0 and x.max() < 40 * 0.0423
    counts = np.bincount((x / 0.0423).astype(int), minlength=40)
    assert counts.min() >= 3 and counts.max() - counts.min() <= 1  # every column sampled


def test_ideal_scanner_recovers_planes_exactly() -> None:
    x, y = node_xy(GRID)
    for h in (np.full(GRID.n, 0.03), 0.01 + 0.004 * x - 0.002 * y):
        np.testing.assert_allclose(scanner(**IDEAL).scan(h, 0), h, atol=1e-14)


def test_ideal_scanner_recovers_planes_on_a_pitch_per_axis() -> None:
    tray = Grid(40, 30, 0.0423, 0.0847)
    x, y = node_xy(tray)
    flat = np.full(tray.n, 0.03)
    np.testing.assert_allclose(scanner(tray, **IDEAL).scan(flat, 0), flat, atol=1e-14)
    # 3 or 4 points per 42.3 µm column, off its centre by at most half a point step
    plane = 0.01 + 0.004 * x - 0.002 * y
    half_step = 0.5 * 10.0 / 800
    np.testing.assert_allclose(scanner(tray, **IDEAL).scan(plane, 0), plane, atol=0.004 * half_step)


def test_ideal_scanner_recovers_a_smooth_surface() -> None:
    x, y = node_xy(GRID)
    h = 0.03 + 0.005 * np.sin(2 * np.pi * x / 2.5) * np.cos(2 * np.pi * y / 3.0)
    measured = scanner(**IDEAL).scan(h, 0)
    # Averaging the bilinear surface over a cell blurs by ≈ p²h''/8: 1.2% of the amplitude.
    assert np.abs(measured - h).max() < 0.015 * 0.005
    assert np.abs(measured - h).max() > 0  # the scan is not a copy of the input


def test_sparse_profiles_are_interpolated_between_rows() -> None:
    _, y = node_xy(GRID)
    h = 0.01 + 0.002 * y
    s = scanner(profile_spacing_mm=2 * GRID.pitch_y, **IDEAL)
    _, lines = s.point_positions()
    assert lines.size == 15
    measured = s.scan(h, 0)
    assert np.isfinite(measured).all()
    # Rows between profiles are filled from their neighbours; a linear slope survives.
    inner = (y > 0.2) & (y < 3.5)
    np.testing.assert_allclose(measured[inner], h[inner], atol=0.002 * 2 * GRID.pitch_y * 0.51)


def test_noise_statistics() -> None:
    s = scanner(noise_sigma_um=2.0, quantisation_um=0.0, dropout_probability=0.0, seed=4)
    h = np.full(GRID.n, 0.03)
    raw = s.profiles(h, 0)
    error = raw.z - 0.03
    assert error.std() == pytest.approx(2e-3, rel=0.03)
    assert abs(error.mean()) < 3 * 2e-3 / np.sqrt(error.size)
    # Ten points per cell: the grid estimate is √10 less noisy.
    cell_error = s.resample([raw]) - h
    assert cell_error.std() == pytest.approx(2e-3 / np.sqrt(10), rel=0.1)


def test_a_scan_in_blocks_counts_every_point_once(monkeypatch: pytest.MonkeyPatch) -> None:
    """Blocks of profile lines (memory) end on a grid row's last profile and are resampled
    into bands of rows: with three profiles a row and four lines a block, a block takes
    two rows, and the sums are the whole array's, bit for bit."""
    s = scanner(seed=3, profile_spacing_mm=GRID.pitch_y / 3, dropout_probability=0.2)
    x, lines = s.point_positions()
    monkeypatch.setattr(scanner_module, "POINTS_AT_ONCE", 4 * x.size)
    h = block(GRID)
    blocks = list(s.profile_blocks(h, 2))
    assert [b.y.size for b in blocks] == [6] * (lines.size // 6) + [lines.size % 6] * (
        lines.size % 6 > 0
    )
    np.testing.assert_array_equal(np.concatenate([b.y for b in blocks]), lines)
    np.testing.assert_array_equal(s.scan(h, 2), s.resample([s.profiles(h, 2)]))
    error = np.concatenate([b.z for b in blocks]) - s.true_surface(h, x, lines)
    assert np.nanstd(error) == pytest.approx(1e-3, rel=0.05)  # every block drew its noise
    assert np.isnan(error).mean() == pytest.approx(0.2, abs=0.02)


def test_quantisation_step_is_visible() -> None:
    s = scanner(noise_sigma_um=0.0, quantisation_um=0.5, dropout_probability=0.0)
    h = np.full(GRID.n, 0.0301234)
    raw = s.profiles(h, 0).z / 0.5e-3
    np.testing.assert_allclose(raw, np.round(raw), atol=1e-9)
    measured = s.scan(h, 0)
    np.testing.assert_allclose(measured, 0.0300, atol=1e-12)  # 60.25 steps of 0.5 µm → 60
    noisy = scanner(noise_sigma_um=1.0, quantisation_um=0.5, dropout_probability=0.0)
    steps = np.unique(np.round(np.diff(np.unique(noisy.profiles(h, 0).z)) / 0.5e-3, 9))
    np.testing.assert_array_equal(steps, [1.0])


def test_dropouts_are_filled_never_zero() -> None:
    h = block(GRID)
    s = scanner(noise_sigma_um=0.0, quantisation_um=0.0, dropout_probability=0.85, seed=2)
    raw = s.profiles(h, 3)
    assert np.isnan(raw.z).mean() == pytest.approx(0.85, abs=0.02)
    measured = s.scan(h, 3)
    assert np.isfinite(measured).all()
    ix, iy = GRID.coords(np.arange(GRID.n))
    inner = (ix >= 10) & (ix < 30) & (iy >= 8) & (iy < 22)
    assert measured[inner].min() > 0.015
    assert np.median(measured[inner]) == pytest.approx(0.03, abs=1e-12)


def test_fill_uses_neighbours() -> None:
    image = np.full((5, 6), 2.0)
    image[1:4, 2:4] = np.nan
    np.testing.assert_allclose(fill_dropouts(image), 2.0)
    lone = np.full((4, 4), np.nan)
    lone[0, 0] = 7.0
    np.testing.assert_allclose(fill_dropouts(lone), 7.0)
    with pytest.raises(RuntimeError, match="no valid point"):
        fill_dropouts(np.full((3, 3), np.nan))


def test_scans_are_seeded_per_layer() -> None:
    h = block(GRID)
    a = scanner(seed=5).scan(h, 2)
    np.testing.assert_array_equal(a, scanner(seed=5).scan(h, 2))
    assert not np.array_equal(a, scanner(seed=5).scan(h, 3))
    assert not np.array_equal(a, scanner(seed=6).scan(h, 2))


def test_a_100_by_100_scan_measures_every_node() -> None:
    """How long it takes is measured by ``benchmarks/bench_scanner.py``."""
    grid = Grid(100, 100)
    h = np.random.default_rng(0).uniform(0.0, 0.1, grid.n)
    measured = scanner(grid).scan(h, 1)
    assert measured.shape == (grid.n,) and np.isfinite(measured).all()


def test_bad_inputs_and_config() -> None:
    with pytest.raises(ValueError, match="shape"):
        scanner().scan(np.zeros(5), 0)
    with pytest.raises(ValueError, match="layer"):
        scanner().scan(np.zeros(GRID.n), -1)
    for field, value in [
        ("dropout_probability", 1.0),
        ("noise_sigma_um", -1.0),
        ("profile_spacing_mm", 0.0),
        ("points_per_profile", 0),
    ]:
        with pytest.raises(ValidationError, match=field):
            ScannerConfig(**{field: value})
    with pytest.raises(ValidationError, match="extra"):
        ScannerConfig(noise=1.0)
