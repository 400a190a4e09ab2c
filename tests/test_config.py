"""Bad job input gets one clear message naming the field and what is allowed."""

from pathlib import Path

import numpy as np
import pytest
import yaml
from inkjet.config import ConfigError, JobConfig, dump_job, load_job, parse_job
from matplotlib import image


def error_of(data: dict) -> str:
    with pytest.raises(ConfigError) as info:
        parse_job(data)
    return str(info.value)


@pytest.mark.parametrize(
    ("data", "expected"),
    [
        ({"grid": {"nx": 1}}, "grid.nx: Input should be greater than or equal to 2"),
        ({"controller": {"v_min_pl": 500, "v_max_pl": 100}}, "v_min_pl (500.0) must not exceed"),
        ({"controller": {"v_min_pl": -1}}, "controller.v_min_pl: Input should be greater"),
        ({"controller": {"horizon": 0}}, "controller.horizon: Input should be greater"),
        ({"model": {"flowability": 0.3}}, "model.flowability 0.3 is outside the stable range"),
        ({"model": {"flowability": -0.1}}, "model.flowability: every flowability must be > 0"),
        ({"model": {"flowability": [0.1, 0.3, 0.1]}}, "model.flowability: must be one number or"),
        ({"model": {"flowability": [0.2, 0.4]}}, "model.flowability [0.2, 0.4] is outside the"),
        ({"model": {"flowability": 0.24}}, "plant.printer.flowability_factor: the printer's K"),
        ({"plant": {"printer": {"flowability_factor": [1, 4.5]}}}, "the printer's K (model × f"),
        ({"model": {"droplet_width": 0}}, "model.droplet_width: every droplet_width must be > 0"),
        ({"model": {"volume_gain": 11}}, "model.volume_gain: Input should be less than or equal"),
        ({"grid": {"nx": 3, "ny": 3}, "controller": {"regions": [4, 3]}}, "more regions than"),
        ({"grid": {"nx": 10, "ny": 3}, "controller": {"regions": [1, 4]}}, "does not fit the 10"),
        ({"model": {"path": "spiral"}}, "path must be one of ['raster', 'serpentine']"),
        ({"controller": {"tiles": [4, 1]}}, "controller.tiles [4, 1] asks for more tiles than"),
        ({"controller": {"regions": [4, 2], "tiles": [2, 3]}}, "at most 4 across and 2 down"),
        ({"controller": {"tiles": [0, 1]}}, "controller.tiles [0, 1] must be at least 1 × 1"),
        ({"colour": "red"}, "colour: Extra inputs are not permitted"),
        ({"plant": {"library": {"source": "/nonexistent.npz"}}}, "no droplet library file"),
        ({"part": {"shape": "/nonexistent.png"}}, "part.shape: no mask file at /nonexistent.png"),
        ({"plant": {"scanner": {"dropout_probability": 1.5}}}, "dropout_probability must be"),
        (
            {"controller": {"tolerance": 1e-3}},
            "controller.tolerance: Input should be less than or equal to 0.0002",
        ),
        (
            {"controller": {"dual_step": "newton"}},
            "controller.dual_step: Input should be 'bb', 'nonmonotone-bb', 'nesterov' or "
            "'scaled-bb'",
        ),
        (
            {"controller": {"sweep_precision": "float16"}},
            "controller.sweep_precision: Input should be 'float64' or 'float32'",
        ),
    ],
)
def test_bad_values_are_named(data: dict, expected: str) -> None:
    assert expected in error_of(data)


@pytest.mark.parametrize(
    ("pitch", "expected"),
    [
        ([0, 1], "grid.pitch_mm: every pitch must be > 0 and ≤ 10 mm, got [0, 1]"),
        ([1], "grid.pitch_mm: must be one number or a pair [x, y] of numbers (mm), got [1]"),
        ([0.1, 0.1, 0.1], "grid.pitch_mm: must be one number or a pair [x, y]"),
        ("a", "grid.pitch_mm: must be one number or a pair [x, y] of numbers (mm), got 'a'"),
        ([0.1, "a"], "grid.pitch_mm: must be one number or a pair [x, y]"),
        (True, "grid.pitch_mm: must be one number or a pair [x, y]"),
        (-0.1, "grid.pitch_mm: every pitch must be > 0 and ≤ 10 mm, got -0.1"),
        ([0.1, 11], "grid.pitch_mm: every pitch must be > 0 and ≤ 10 mm, got [0.1, 11]"),
    ],
)
def test_bad_pitches_are_named(pitch: object, expected: str) -> None:
    assert expected in error_of({"grid": {"pitch_mm": pitch}})


def test_a_pitch_per_axis() -> None:
    square = parse_job({"grid": {"pitch_mm": 0.1}})
    assert square.grid.pitch_mm == 0.1 and square.grid.pitch_xy == (0.1, 0.1)
    tray = parse_job({"grid": {"pitch_mm": [0.0423, 0.0847]}})
    assert tray.grid.pitch_xy == (0.0423, 0.0847)
    assert tray.nominal_volume_pl == pytest.approx(0.03 * 0.0423 * 0.0847 / 1e-6)
    assert parse_job(yaml.safe_load(dump_job(tray))) == tray
    assert "pitch_mm: 0.125\n" in dump_job(JobConfig())  # one number stays one number
    # the stable K is the square-grid K of the busiest node's weighted links
    message = error_of({"grid": {"pitch_mm": [0.05, 0.1]}, "model": {"flowability": 0.21}})
    assert "stable range 0 < K ≤ 0.2 of the 0.05 × 0.1 mm grid" in message


def test_a_production_tray_is_a_valid_grid() -> None:
    """No fixed bound on the grid: a 3000 × 2000 bed and the 11,575 × 4,606 tray validate
    (what a cluster takes is the coordinator's admission, by memory per worker)."""
    for nx, ny in ((3000, 2000), (11575, 4606)):
        job = parse_job({"grid": {"nx": nx, "ny": ny}, "controller": {"regions": [32, 16]}})
        assert (job.grid.nx, job.grid.ny) == (nx, ny)
    job = parse_job({"controller": {"regions": [4, 2], "tiles": [2, 2]}})
    assert job.controller.tiles == (2, 2)


def test_every_problem_is_reported_at_once() -> None:
    message = error_of({"grid": {"nx": 0, "ny": 0}, "part": {"layers": 0}})
    assert {"grid.nx", "grid.ny", "part.layers"} <= {
        line.split(":")[0] for line in message.splitlines()
    }


def test_mask_must_match_grid(tmp_path: Path) -> None:
    mask = tmp_path / "part.png"
    image.imsave(mask, np.zeros((8, 12)), cmap="gray")
    assert "is 12 × 8 pixels but the grid is 10 × 10" in error_of(
        {"grid": {"nx": 10, "ny": 10}, "part": {"shape": str(mask)}}
    )
    job = parse_job({"grid": {"nx": 12, "ny": 8}, "part": {"shape": str(mask)}})
    assert job.part.shape == str(mask)


def test_corrupt_mask(tmp_path: Path) -> None:
    mask = tmp_path / "broken.png"
    mask.write_bytes(b"not a png")
    assert "is not a readable PNG image" in error_of({"part": {"shape": str(mask)}})


def test_job_file_errors(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read it"):
        load_job(tmp_path / "missing.yaml")
    broken = tmp_path / "broken.yaml"
    broken.write_text("grid: {nx: [")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_job(broken)
    listing = tmp_path / "list.yaml"
    listing.write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError, match="expected a mapping"):
        load_job(listing)


def test_default_job_is_the_papers_t_shape() -> None:
    job = JobConfig()
    assert (job.grid.nx, job.grid.ny, job.part.layers, job.part.layer_height_mm) == (
        60,
        60,
        5,
        0.03,
    )
    assert (job.controller.kind, job.controller.horizon, job.part.shape) == ("dmpc", 5, "t-shape")
    assert job.nominal_volume_pl == pytest.approx(0.03 * 0.125**2 / 1e-6)
