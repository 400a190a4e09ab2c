"""Scan files: the three formats round-trip, units and pitches are honoured, bad files are
refused naming the file and the fault."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from inkjet.model.grid import Grid
from inkjet.plant.scans import (
    FORMAT,
    Scan,
    ScanError,
    from_grid,
    on_grid,
    read,
    write_array,
    write_csv,
)
from PIL import Image

GRID = Grid(20, 16, 0.125, 0.1)


def plane(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """A sloped plane (mm): linear interpolation reproduces it exactly."""
    return 0.05 + 0.02 * x - 0.03 * y


def nodes_xy(grid: Grid) -> tuple[np.ndarray, np.ndarray]:
    x = grid.pitch_x * (np.arange(grid.nx) + 0.5)
    y = grid.pitch_y * (np.arange(grid.ny) + 0.5)
    yy, xx = np.meshgrid(y, x, indexing="ij")
    return xx.ravel(), yy.ravel()


@pytest.mark.parametrize("suffix", [".csv", ".npy", ".tif"])
@pytest.mark.parametrize("units", ["mm", "um", "µm"])
def test_a_scan_of_the_grid_round_trips(tmp_path: Path, suffix: str, units: str) -> None:
    heights = np.random.default_rng(1).uniform(0.0, 0.2, GRID.n)
    path = tmp_path / f"scan{suffix}"
    scan = from_grid(heights, GRID, units)
    write_csv(path, scan) if suffix == ".csv" else write_array(path, scan)
    back = on_grid(read(path), GRID, 0.0, path)
    # TIFF holds 32-bit floats; CSV and .npy the double itself (one rounding for µm)
    atol = 1e-7 if suffix == ".tif" else 1e-15
    np.testing.assert_allclose(back, heights, rtol=0, atol=atol)
    if suffix == ".csv" and units == "mm":
        assert np.array_equal(back, heights)


def test_a_finer_scan_is_resampled_onto_the_nodes(tmp_path: Path) -> None:
    """A plane scanned at 0.05 mm in µm, from an origin of its own, lands on the nodes exactly."""
    pitch, origin = (0.05, 0.04), (0.01, 0.02)
    xs = origin[0] + pitch[0] * np.arange(60)
    ys = origin[1] + pitch[1] * np.arange(45)
    z_um = plane(*np.meshgrid(xs, ys, indexing="xy")) * 1000
    path = tmp_path / "fine.npy"
    write_array(path, Scan(z_um, pitch, "um", origin))
    np.testing.assert_allclose(
        on_grid(read(path), GRID, 0.0, path), plane(*nodes_xy(GRID)), atol=1e-12
    )


def test_a_coarser_scan_is_interpolated_bilinearly(tmp_path: Path) -> None:
    """A smooth bump scanned at twice the pitch: linear interpolation within its curvature."""
    pitch = (0.25, 0.2)
    xs, ys = pitch[0] * (np.arange(10) + 0.5), pitch[1] * (np.arange(8) + 0.5)

    def bump(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return 0.1 * np.exp(-((x - 1.2) ** 2 + (y - 0.8) ** 2))

    path = tmp_path / "coarse.csv"
    write_csv(path, Scan(bump(*np.meshgrid(xs, ys, indexing="xy")), pitch))
    got = on_grid(read(path), GRID, 0.0, path)
    # linear interpolation's error is at most h²/8 · max|f''| per axis
    bound = (pitch[0] ** 2 + pitch[1] ** 2) / 8 * 0.2
    assert np.abs(got - bump(*nodes_xy(GRID))).max() < bound


def test_dropouts_below_the_limit_are_filled_from_neighbours(tmp_path: Path) -> None:
    heights = np.full(GRID.n, 0.09)
    path = tmp_path / "holes.csv"
    write_csv(path, from_grid(heights, GRID))
    text = path.read_text().splitlines()
    first = len([line for line in text if line.startswith("#")])
    row = text[first + 3].split(",")
    row[0], row[5] = "", "nan"  # an empty field and a NaN: both dropouts
    text[first + 3] = ",".join(row)
    text[first + 4] = text[first + 4].rsplit(",", 1)[0] + ","  # a trailing empty field
    path.write_text("\n".join(text) + "\n")
    np.testing.assert_allclose(on_grid(read(path), GRID, 0.01, path), 0.09)
    with pytest.raises(ScanError, match=r"holes.csv: 0.9% of the points are missing .* 0.5%"):
        on_grid(read(path), GRID, 0.005, path)


def test_a_scan_too_small_for_the_bed_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "small.npy"
    write_array(path, Scan(np.zeros((GRID.ny, GRID.nx - 2)), (GRID.pitch_x, GRID.pitch_y)))
    with pytest.raises(ScanError, match=r"small.npy: wrong shape: its 16 × 18 points"):
        on_grid(read(path), GRID, 0.0, path)


def test_unknown_units_and_missing_pitch_are_refused(tmp_path: Path) -> None:
    path = tmp_path / "inches.csv"
    path.write_text(f"# format: {FORMAT}\n# units: in\n# pitch_mm: 0.1\n1,2\n3,4\n")
    with pytest.raises(ScanError, match=r"inches.csv: units must be one of mm, um, µm, got 'in'"):
        read(path)
    path.write_text(f"# format: {FORMAT}\n# units: mm\n1,2\n3,4\n")
    with pytest.raises(ScanError, match="pitch_mm is missing"):
        read(path)


@pytest.mark.parametrize(
    ("name", "content", "fault"),
    [
        ("notes.csv", "hello, world\n", "has no '# format"),
        ("ragged.csv", f"# format: {FORMAT}\n# units: mm\n# pitch_mm: 0.1\n1,2\n3\n", "not a scan"),
        ("text.csv", f"# format: {FORMAT}\n# units: mm\n# pitch_mm: 0.1\n1,a\n", "not a scan"),
        ("binary.csv", b"\x89PNG\x00\xff", "not a text file"),
        ("scan.png", "", "suffix must be one of"),
        ("nosidecar.npy", None, "its sidecar nosidecar.json is missing"),
    ],
)
def test_files_that_are_not_scans_are_refused(
    tmp_path: Path, name: str, content: str | bytes | None, fault: str
) -> None:
    path = tmp_path / name
    if isinstance(content, bytes):
        path.write_bytes(content)
    elif content is None:
        np.save(path, np.zeros((2, 2)))
    else:
        path.write_text(content)
    with pytest.raises(ScanError, match=f"{name}: .*{fault}" if "suffix" not in fault else fault):
        read(path)


def test_an_integer_tiff_and_infinite_heights_are_refused(tmp_path: Path) -> None:
    tiff = tmp_path / "grey.tif"
    Image.fromarray(np.zeros((4, 4), np.uint8)).save(tiff)
    tiff.with_suffix(".json").write_text(json.dumps({"units": "mm", "pitch_mm": 0.1}))
    with pytest.raises(ScanError, match=r"grey.tif: a TIFF scan must be 32-bit float \(mode 'F'\)"):
        read(tiff)
    inf = tmp_path / "inf.npy"
    write_array(inf, Scan(np.array([[0.0, np.inf], [0.0, 0.0]]), (0.1, 0.1)))
    with pytest.raises(ScanError, match=r"inf\.npy: infinite heights"):
        read(inf)


def test_a_csv_rounded_as_a_scanner_exports_reads_back_rounded(tmp_path: Path) -> None:
    heights = np.random.default_rng(2).uniform(0.0, 0.2, GRID.n)
    path = tmp_path / "rounded.csv"
    write_csv(path, replace(from_grid(heights, GRID, "um"), layer=4), decimals=1)
    assert "# layer: 4" in path.read_text()
    back = on_grid(read(path), GRID, 0.0, path)
    np.testing.assert_allclose(back, np.round(heights * 1000, 1) / 1000, rtol=0, atol=1e-15)
