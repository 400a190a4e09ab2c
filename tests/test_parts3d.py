"""3-D parts: STL solids sliced onto the grid, folders of per-layer masks, and the
references that follow them layer by layer."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh
from inkjet.config import ConfigError, JobConfig, parse_job
from inkjet.model.grid import Grid
from inkjet.model.parts import SHAPES, MaskError, load_part
from inkjet.model.tiles import Tile
from inkjet.mpc.job_model import build_control_model
from inkjet.printing.closed_loop import run_job
from matplotlib import image

GRID = Grid(40, 40, 0.125)  # a 5 × 5 mm bed
LAYER = 0.03


def stl(mesh: trimesh.Trimesh, path: Path) -> Path:
    mesh.export(path)
    return path


def test_a_cube_slices_to_its_square_in_every_layer(tmp_path: Path) -> None:
    cube = stl(trimesh.creation.box((2.0, 1.5, 0.3)), tmp_path / "cube.stl")
    part = load_part(str(cube), GRID, 10, LAYER)
    areas = part.slices.sum(axis=1) * GRID.cell_area
    np.testing.assert_allclose(areas, 2.0 * 1.5, rtol=0.1)  # a pixel's worth at the rim
    assert (part.slices == part.slices[0]).all(), "a prism: the same square every layer"
    ix, iy = GRID.coords(np.flatnonzero(part.slices[0]))
    centre = (np.array([ix.mean(), iy.mean()]) + 0.5) * GRID.pitch_x
    np.testing.assert_allclose(centre, [2.5, 2.5], atol=GRID.pitch_x)  # centred on the bed


def test_a_cone_narrows_and_its_reference_holds_its_volume(tmp_path: Path) -> None:
    radius, height = 2.0, 0.6
    cone = stl(
        trimesh.creation.cone(radius=radius, height=height, sections=128), tmp_path / "c.stl"
    )
    layers = round(height / LAYER)
    part = load_part(str(cone), GRID, layers, LAYER)
    areas = part.slices.sum(axis=1) * GRID.cell_area
    z = (np.arange(layers) + 0.5) * LAYER
    expected = np.pi * (radius * (1 - z / height)) ** 2
    rim = 2 * np.pi * radius * (1 - z / height) * GRID.pitch_x  # one pixel around the edge
    assert (np.abs(areas - expected) <= rim + GRID.cell_area).all()
    assert (np.diff(areas) <= 0).all(), "it narrows"
    # the reference after all layers holds the sliced volume, within a pixel ring per slice
    model_volume = LAYER * part.covered(layers).sum() * GRID.cell_area
    assert abs(model_volume - np.pi * radius**2 * height / 3) <= LAYER * rim.sum() + 1e-9


def test_a_folder_of_masks_is_a_part_with_one_footprint_per_layer(tmp_path: Path) -> None:
    for k, width in enumerate((30, 20, 10)):
        mask = np.ones((40, 40))
        mask[5 : 5 + width, 5 : 5 + width] = 0.0  # dark = print
        image.imsave(tmp_path / f"layer_{k:03d}.png", mask, cmap="gray", vmin=0, vmax=1)
    part = load_part(str(tmp_path), GRID, 3, LAYER)
    assert part.slices.sum(axis=1).tolist() == [900, 400, 100]
    model = build_control_model(
        JobConfig.model_validate(
            {"grid": {"nx": 40, "ny": 40}, "part": {"shape": str(tmp_path), "layers": 3}}
        )
    )
    r = model.references(1)  # printing layer 1: r_0 after 1 layer, r_1 after 2 …
    assert r[0].sum() == pytest.approx(LAYER * 900) and r[1].sum() == pytest.approx(LAYER * 1300)
    u = model.input_references(1)  # ū over the horizon follows the slices ahead
    assert (u[0] > 0).sum() == 400 and (u[1] > 0).sum() == 100
    # a worker reads them on its tile only, computed there: the whole grid's values
    tile = Tile(model.grid, 3, 20, 8, 25)
    np.testing.assert_array_equal(model.references(1, tile), r[:, tile.nodes])
    np.testing.assert_array_equal(model.input_references(1, tile.nodes), u[:, tile.nodes])
    assert (part.covered(4, tile.nodes) == part.covered(4)[tile.nodes]).all()


@pytest.mark.parametrize("shape", ["t-shape", "square"])
def test_built_in_shapes_are_the_same_masks_without_bed_sized_float_images(shape) -> None:
    nx, ny = 37, 23
    xx, yy = np.meshgrid((np.arange(nx) + 0.5) / nx, (np.arange(ny) + 0.5) / ny)
    if shape == "t-shape":
        bar = (xx > 0.15) & (xx < 0.85) & (yy > 0.15) & (yy < 0.40)
        expected = bar | ((xx > 0.38) & (xx < 0.62) & (yy >= 0.40) & (yy < 0.85))
    else:
        expected = (xx > 0.15) & (xx < 0.85) & (yy > 0.15) & (yy < 0.85)
    assert (SHAPES[shape](nx, ny) == expected).all()


def test_a_cone_prints_closed_loop_better_than_open_loop(tmp_path: Path) -> None:
    cone = stl(trimesh.creation.cone(radius=2.0, height=0.24, sections=64), tmp_path / "c.stl")
    job = JobConfig.model_validate(
        {
            "grid": {"nx": 40, "ny": 40},
            "part": {"shape": str(cone), "layers": 8},
            "controller": {"horizon": 3, "regions": [2, 2]},
        }
    )
    runs = run_job(job)
    assert runs["dmpc"].tracking_error() < 0.97 * runs["ol"].tracking_error()


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda d: stl(trimesh.creation.box((9.0, 1.0, 0.3)), d / "wide.stl"), "larger than"),
        (lambda d: _open_box(d / "open.stl"), "not watertight"),
        (lambda d: _text(d / "junk.stl", "solid nothing\nendsolid"), "no triangles"),
        (lambda d: _text(d / "noise.stl", "\x00\x01 not an stl at all"), "STL"),
        (lambda d: stl(trimesh.creation.box((0.05, 0.05, 0.3)), d / "tiny.stl"), "no node"),
        (lambda d: _folder_with_gap(d), "no mask for layer number 1"),
    ],
)
def test_bad_parts_are_refused_naming_the_field(tmp_path: Path, make, message) -> None:
    shape = make(tmp_path)
    with pytest.raises(ConfigError) as err:
        parse_job({"grid": {"nx": 40, "ny": 40}, "part": {"shape": str(shape), "layers": 3}})
    assert "part.shape" in str(err.value) and message in str(err.value)


def _open_box(path: Path) -> Path:
    box = trimesh.creation.box((1.0, 1.0, 0.3))
    box.update_faces(np.arange(len(box.faces)) != 0)  # a face missing: a hole
    return stl(box, path)


def _text(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def _folder_with_gap(root: Path) -> Path:
    folder = root / "slices"
    folder.mkdir()
    for k in (0, 2):
        mask = np.zeros((40, 40))
        image.imsave(folder / f"layer_{k}.png", mask, cmap="gray", vmin=0, vmax=1)
    return folder


def test_load_part_rejects_an_unknown_shape() -> None:
    with pytest.raises(MaskError, match="none of"):
        load_part("part.obj", GRID, 3, LAYER)
