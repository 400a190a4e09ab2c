"""Droplet library: synthetic statistics, mean droplet, shifts, file format and its errors."""

from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np
import pytest
from helpers import synthetic_library
from inkjet.model.droplet import PICOLITRE_MM3, gaussian_stencil
from inkjet.model.library import DropletLibrary, DropletLibraryConfig, DropletLibraryError
from pydantic import ValidationError

PITCH = 0.125


def centroid(stencils: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(x, y) centroid of each stencil relative to its centre cell, in cells."""
    size = stencils.shape[-1]
    r = np.arange(size) - size // 2
    mass = stencils.sum(axis=(1, 2))
    return (stencils.sum(axis=1) @ r) / mass, (stencils.sum(axis=2) @ r) / mass


def gaussian_profile(
    sigma_mm: float, pitch: float, size: int, centre: tuple[float, float], peak: float = 0.02
) -> np.ndarray:
    """A sampled Gaussian bump (mm) as a measured profile would look, centre in mm."""
    pos = np.arange(size) * pitch
    gx = np.exp(-0.5 * ((pos - centre[0]) / sigma_mm) ** 2)
    gy = np.exp(-0.5 * ((pos - centre[1]) / sigma_mm) ** 2)
    return peak * np.outer(gy, gx)


def write(path: Path, **arrays) -> Path:
    np.savez(path, **arrays)
    return path


# --- configuration ----------------------------------------------------------------------------


def test_config_defaults_match_the_paper() -> None:
    c = DropletLibraryConfig()
    assert (c.source, c.count, c.stencil_radius) == ("synthetic", 167, 2)
    assert DropletLibraryConfig(source="my_drops.npz").source == Path("my_drops.npz")


@pytest.mark.parametrize(
    ("field", "value", "words"),
    [
        ("volume_sigma", 1.0, "< 1"),
        ("width_sigma", -0.1, "≥ 0"),
        ("placement_sigma", 2.0, "< 1"),
        ("count", 0, "≥ 1"),
        ("nominal_width", 0.0, "> 0"),
        ("stencil_radius", -1, "between 0 and 10"),
    ],
)
def test_config_rejects_out_of_range_values(field: str, value: float, words: str) -> None:
    with pytest.raises(ValidationError) as err:
        DropletLibraryConfig(**{field: value})
    assert field in str(err.value) and words in str(err.value)


def test_config_forbids_unknown_fields() -> None:
    with pytest.raises(ValidationError, match="volume_sigmaa"):
        DropletLibraryConfig(volume_sigmaa=0.1)


# --- synthetic library --------------------------------------------------------------------------


def test_synthetic_statistics_follow_the_configured_sigmas() -> None:
    lib = synthetic_library(count=5000, volume_sigma=0.08, width_sigma=0.12, nominal_width=0.5)
    assert lib.stencils.shape == (5000, 5, 5)
    assert lib.volume_factors.mean() == pytest.approx(1.0, abs=0.005)
    assert lib.volume_factors.std() == pytest.approx(0.08, abs=0.005)
    assert lib.widths.mean() == pytest.approx(0.5, abs=0.005)
    assert (lib.widths / 0.5).std() == pytest.approx(0.12, abs=0.006)
    np.testing.assert_allclose(lib.stencils.sum(axis=(1, 2)), 1.0, atol=1e-12)
    # Wider droplets put less of their volume on the centre node.
    order = np.argsort(lib.widths)
    assert lib.stencils[order[0], 2, 2] > lib.stencils[order[-1], 2, 2]


def test_synthetic_is_seeded_and_clipped_positive() -> None:
    a, b, c = synthetic_library(1), synthetic_library(1), synthetic_library(2)
    np.testing.assert_array_equal(a.stencils, b.stencils)
    np.testing.assert_array_equal(a.volume_factors, b.volume_factors)
    assert not np.array_equal(a.volume_factors, c.volume_factors)
    wild = synthetic_library(count=2000, volume_sigma=0.9, width_sigma=0.9)
    assert wild.volume_factors.min() > 0 and wild.widths.min() > 0


def test_zero_sigmas_give_identical_nominal_droplets() -> None:
    lib = synthetic_library(count=10, volume_sigma=0.0, width_sigma=0.0)
    np.testing.assert_array_equal(lib.volume_factors, 1.0)
    for s in lib.stencils:
        np.testing.assert_allclose(s, gaussian_stencil(0.45, 2), atol=1e-15)


def test_mean_stencil_is_volume_weighted_and_sums_to_one() -> None:
    lib = synthetic_library(count=400)
    mean = lib.mean_stencil()
    assert mean.sum() == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(mean, mean[::-1, ::-1], atol=1e-12)  # symmetric
    narrow, wide = gaussian_stencil(0.3, 2), gaussian_stencil(0.8, 2)
    two = DropletLibrary(np.stack([narrow, wide]), np.array([1.0, 3.0]))
    np.testing.assert_allclose(two.mean_stencil(), (narrow + 3 * wide) / 4, atol=1e-15)
    assert two.mean_volume_factor() == pytest.approx(2.0)


def test_shifted_gaussians_move_their_centroid() -> None:
    lib = synthetic_library(count=20)
    idx = np.arange(20)
    shifts = np.random.default_rng(3).uniform(-0.5, 0.5, (20, 2))
    np.testing.assert_allclose(
        lib.shifted_stencils(idx, np.zeros((20, 2))), lib.stencils, atol=1e-15
    )
    moved = lib.shifted_stencils(idx, shifts)
    assert moved.shape == (20, 5, 5)
    for m in (0, 7, 13):
        expected = gaussian_stencil(lib.widths[m], 2, tuple(shifts[m]))
        np.testing.assert_allclose(moved[m], expected, atol=1e-15)
    # Cell integration of a narrow spot biases the centroid slightly (~exp(-2π²σ²)/π).
    cx, cy = centroid(moved)
    np.testing.assert_allclose(cx, shifts[:, 0], atol=0.02)
    np.testing.assert_allclose(cy, shifts[:, 1], atol=0.02)


def test_shifted_measured_droplets_keep_mass_and_move_exactly() -> None:
    base = synthetic_library(count=6)
    measured = DropletLibrary(base.stencils, base.volume_factors)  # no widths: interpolated
    shifts = np.array([[0.3, -0.2], [-0.5, 0.5], [0.0, 0.0], [0.1, 0.4], [-0.25, 0.0], [0.5, 0]])
    moved = measured.shifted_stencils(np.arange(6), shifts)
    assert moved.shape == (6, 7, 7)
    np.testing.assert_allclose(moved.sum(axis=(1, 2)), 1.0, atol=1e-12)
    assert moved.min() >= 0
    cx, cy = centroid(moved)
    np.testing.assert_allclose(cx, shifts[:, 0] + centroid(base.stencils)[0], atol=1e-12)
    np.testing.assert_allclose(cy, shifts[:, 1] + centroid(base.stencils)[1], atol=1e-12)
    np.testing.assert_allclose(moved[2, 1:-1, 1:-1], base.stencils[2], atol=1e-15)
    with pytest.raises(ValueError, match="sub-pitch"):
        measured.shifted_stencils(np.array([0]), np.array([[0.7, 0.0]]))


# --- file format --------------------------------------------------------------------------------


def test_save_load_round_trip(tmp_path: Path) -> None:
    lib = synthetic_library(count=30)
    path = tmp_path / "library"  # no suffix: must not become library.npz
    lib.save(path, pitch_mm=PITCH, nominal_volume_pl=80.0)
    assert path.is_file()
    back = DropletLibrary.load(path, grid_pitch=PITCH, stencil_radius=2)
    np.testing.assert_allclose(back.stencils, lib.stencils, atol=1e-12)
    np.testing.assert_allclose(
        back.volume_factors, lib.volume_factors / lib.mean_volume_factor(), rtol=1e-12
    )
    assert back.volume_factors.mean() == pytest.approx(1.0)
    assert back.nominal_volume_pl == pytest.approx(80.0 * lib.mean_volume_factor())
    assert back.pitch_mm == PITCH
    back.save(tmp_path / "again.npz")  # a loaded library knows its scale
    again = DropletLibrary.load(tmp_path / "again.npz", PITCH, 2)
    np.testing.assert_allclose(again.stencils, back.stencils, atol=1e-12)


def test_saving_a_synthetic_library_needs_its_scale(tmp_path: Path) -> None:
    with pytest.raises(DropletLibraryError, match="pitch_mm and nominal_volume_pl"):
        synthetic_library(count=3).save(tmp_path / "x.npz")


def test_load_resamples_fine_profiles_onto_the_grid(tmp_path: Path) -> None:
    fine = PITCH / 10
    sigma_mm = 0.45 * PITCH
    heights = np.stack(
        [
            gaussian_profile(sigma_mm, fine, 61, (0.31, 0.42)),
            2 * gaussian_profile(sigma_mm, fine, 61, (0.40, 0.37)),
        ]
    )
    path = write(tmp_path / "measured.npz", heights=heights, pitch_mm=fine)
    lib = DropletLibrary.load(path, grid_pitch=PITCH, stencil_radius=2)
    volumes = heights.sum(axis=(1, 2)) * fine**2
    np.testing.assert_allclose(lib.volume_factors, [2 / 3, 4 / 3], rtol=1e-6)  # array edges
    assert lib.nominal_volume_pl == pytest.approx(volumes.mean() / PICOLITRE_MM3, rel=1e-12)
    for s in lib.stencils:
        np.testing.assert_allclose(s, gaussian_stencil(0.45, 2), atol=2e-3)
    cx, cy = centroid(lib.stencils)
    np.testing.assert_allclose([cx, cy], 0.0, atol=1e-4)


def test_load_conserves_volume_for_an_odd_pitch_ratio(tmp_path: Path) -> None:
    coarse = 0.05  # 2.5 samples per grid pitch: cells split samples
    heights = gaussian_profile(0.12, coarse, 25, (0.53, 0.61))[None]
    path = write(tmp_path / "odd.npz", heights=heights, pitch_mm=coarse)
    lib = DropletLibrary.load(path, grid_pitch=PITCH, stencil_radius=3)
    assert lib.stencils.shape == (1, 7, 7)
    assert lib.stencils.sum() == pytest.approx(1.0, abs=1e-12)
    cx, cy = centroid(lib.stencils)
    np.testing.assert_allclose([cx, cy], 0.0, atol=1e-3)
    assert lib.nominal_volume_pl == pytest.approx(heights.sum() * coarse**2 / PICOLITRE_MM3)


def spread_mm(stencils: np.ndarray, pitch: tuple[float, float]) -> np.ndarray:
    """(x, y) standard deviation (mm) of the spot each stencil integrates over cells of
    ``pitch`` (x, y) mm: the stencil's, less the cells' own 1/12 (Sheppard's correction)."""
    size = stencils.shape[-1]
    r = np.arange(size) - size // 2
    cx, cy = centroid(stencils)
    var_x = (stencils.sum(axis=1) @ r**2) / stencils.sum(axis=(1, 2)) - cx**2
    var_y = (stencils.sum(axis=2) @ r**2) / stencils.sum(axis=(1, 2)) - cy**2
    return np.sqrt(np.stack([var_x, var_y], axis=1) - 1 / 12) * np.array(pitch)


def test_synthetic_droplets_are_round_in_mm_on_a_pitch_per_axis() -> None:
    """600 × 300 dpi: a droplet spans twice as many nodes along x as along y."""
    tray = (0.0423, 0.0847)
    config = DropletLibraryConfig(count=5, nominal_width=1.0, stencil_radius=6)
    lib = DropletLibrary.synthetic(config, np.random.default_rng(0), tray)
    mean_pitch = np.sqrt(tray[0] * tray[1])  # σ is the width in mean pitches, on both axes
    expected = np.repeat((lib.widths * mean_pitch)[:, None], 2, axis=1)
    np.testing.assert_allclose(spread_mm(lib.stencils, tray), expected, rtol=2e-3)
    shifted = lib.shifted_stencils(np.arange(5), np.full((5, 2), 0.3))
    np.testing.assert_allclose(spread_mm(shifted, tray), expected, rtol=2e-3)
    cx, cy = centroid(shifted)
    np.testing.assert_allclose([cx, cy], 0.3, atol=1e-3)


def test_load_resamples_onto_a_pitch_per_axis(tmp_path: Path) -> None:
    tray = (0.0423, 0.0847)
    fine = 0.005
    heights = gaussian_profile(0.06, fine, 121, (0.31, 0.29))[None]
    path = write(tmp_path / "round.npz", heights=heights, pitch_mm=fine)
    lib = DropletLibrary.load(path, grid_pitch=tray, stencil_radius=4)
    assert lib.stencils.shape == (1, 9, 9) and lib.pitch_mm == tray
    cx, cy = centroid(lib.stencils)
    np.testing.assert_allclose([cx, cy], 0.0, atol=1e-3)
    spread = spread_mm(lib.stencils, tray)
    np.testing.assert_allclose(spread[0], 0.06, rtol=0.06)  # round, up to the cells' p²/12
    with pytest.raises(DropletLibraryError, match="one pitch_mm"):
        lib.save(tmp_path / "again.npz")


def test_load_warns_when_the_stencil_crops_the_droplet(tmp_path: Path) -> None:
    heights = gaussian_profile(0.3, PITCH / 5, 41, (0.5, 0.5))[None]
    path = write(tmp_path / "wide.npz", heights=heights, pitch_mm=PITCH / 5)
    with pytest.warns(UserWarning, match="larger stencil_radius"):
        lib = DropletLibrary.load(path, grid_pitch=PITCH, stencil_radius=1)
    assert lib.stencils.sum() == pytest.approx(1.0)


def test_from_config_loads_a_file_source(tmp_path: Path) -> None:
    synthetic_library(count=4).save(tmp_path / "lib.npz", pitch_mm=PITCH, nominal_volume_pl=10.0)
    config = DropletLibraryConfig(source=tmp_path / "lib.npz", stencil_radius=3)
    lib = DropletLibrary.from_config(config, PITCH, np.random.default_rng(0))
    assert lib.stencils.shape == (4, 7, 7) and lib.widths is None


GOOD = gaussian_profile(0.06, PITCH / 4, 21, (0.30, 0.32))[None]


@pytest.mark.parametrize(
    ("arrays", "words"),
    [
        ({"pitch_mm": 0.1}, "missing key(s) ['heights']"),
        ({"heights": GOOD}, "missing key(s) ['pitch_mm']"),
        ({"heights": GOOD[0], "pitch_mm": 0.1}, "heights[None]"),
        ({"heights": GOOD[None], "pitch_mm": 0.1}, "must be 3-D"),
        ({"heights": GOOD - 1e-3, "pitch_mm": 0.1}, "≥ 0"),
        ({"heights": np.where(GOOD > 0.01, np.nan, GOOD), "pitch_mm": 0.1}, "NaN"),
        ({"heights": np.concatenate([GOOD, 0 * GOOD]), "pitch_mm": 0.1}, "(s) 1 are all zero"),
        ({"heights": GOOD, "pitch_mm": 0.0}, "pitch_mm must be a finite number > 0"),
        ({"heights": GOOD, "pitch_mm": -0.1}, "pitch_mm must be a finite number > 0"),
        ({"heights": GOOD, "pitch_mm": [0.1, 0.1]}, "pitch_mm must be a single number"),
        ({"heights": np.full((1, 3, 3), "a"), "pitch_mm": 0.1}, "numeric"),
        ({"heights": np.zeros((0, 3, 3)), "pitch_mm": 0.1}, "empty"),
    ],
)
def test_bad_library_contents_are_explained(tmp_path: Path, arrays: dict, words: str) -> None:
    path = write(tmp_path / "bad.npz", **arrays)
    with pytest.raises(DropletLibraryError) as err:
        DropletLibrary.load(path, PITCH)
    assert words in str(err.value) and "bad.npz" in str(err.value)


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(DropletLibraryError, match="not found"):
        DropletLibrary.load(tmp_path / "nope.npz", PITCH)


def test_not_an_npz(tmp_path: Path) -> None:
    text = tmp_path / "drops.npz"
    text.write_text("heights,pitch\n1,2\n")
    with pytest.raises(DropletLibraryError, match=r"not a valid \.npz"):
        DropletLibrary.load(text, PITCH)
    single = tmp_path / "drops.npy"
    np.save(single, GOOD)
    with pytest.raises(DropletLibraryError, match="single array"):
        DropletLibrary.load(single, PITCH)


def test_corrupt_npz(tmp_path: Path) -> None:
    good = write(tmp_path / "good.npz", heights=GOOD, pitch_mm=0.1)
    data = good.read_bytes()
    truncated = tmp_path / "truncated.npz"
    truncated.write_bytes(data[: len(data) // 2])
    with pytest.raises(DropletLibraryError, match=r"not a valid \.npz"):
        DropletLibrary.load(truncated, PITCH)
    assert zipfile.is_zipfile(good)


def test_load_rejects_bad_arguments(tmp_path: Path) -> None:
    path = write(tmp_path / "ok.npz", heights=GOOD, pitch_mm=0.1)
    with pytest.raises(DropletLibraryError, match="grid_pitch"):
        DropletLibrary.load(path, 0.0)
    with pytest.raises(DropletLibraryError, match="stencil_radius"):
        DropletLibrary.load(path, PITCH, stencil_radius=-1)
