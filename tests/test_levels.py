"""Drop levels: error diffusion along the path lands on the head's levels, keeps the layer's
volume, and the plant prints exactly the diffused levels."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from inkjet.config import ConfigError, JobConfig, parse_job
from inkjet.model.grid import Grid
from inkjet.model.levels import DropSizes, diffuse
from inkjet.model.path import printing_path
from inkjet.plant.emulated import Plant

COARSE = DropSizes(volume_pl=156.25, max_drops=6).levels


@settings(max_examples=200, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    nx=st.integers(2, 12),
    ny=st.integers(2, 12),
    path=st.sampled_from(["raster", "serpentine"]),
)
def test_diffusion_lands_on_levels_and_keeps_the_volume(seed, nx, ny, path) -> None:
    grid = Grid(nx, ny)
    order = printing_path(path, grid)
    rng = np.random.default_rng(seed)
    pattern = rng.uniform(0.0, COARSE[-1], grid.n)
    printed = diffuse(pattern, COARSE, order)
    assert np.isin(printed, COARSE).all()
    step = COARSE[1] - COARSE[0]
    assert abs(printed.sum() - pattern.sum()) <= step / 2 + 1e-9
    # every prefix of the path is kept too: the carry never exceeds half a step
    prefix_error = np.cumsum(pattern[order] - printed[order])
    assert np.abs(prefix_error).max() <= step / 2 + 1e-9


def test_a_pattern_already_on_levels_is_printed_as_it_is() -> None:
    grid = Grid(5, 4)
    order = printing_path("raster", grid)
    pattern = COARSE[np.random.default_rng(1).integers(0, COARSE.size, grid.n)]
    np.testing.assert_array_equal(diffuse(pattern, COARSE, order), pattern)


def test_the_plant_prints_the_diffused_levels() -> None:
    job = JobConfig.model_validate(
        {
            "grid": {"nx": 12, "ny": 10},
            "plant": {"printer": {"drop_levels_pl": {"volume_pl": 156.25, "max_drops": 6}}},
        }
    )
    continuous = JobConfig.model_validate({"grid": {"nx": 12, "ny": 10}})
    pattern = np.random.default_rng(2).uniform(0, 900, 120)
    levelled, plain = Plant.from_job(job), Plant.from_job(continuous)
    on_levels = levelled.printer.printed_volumes(pattern)
    levelled.print_layer(pattern, 0)
    plain.print_layer(on_levels, 0)
    np.testing.assert_array_equal(levelled.heights, plain.heights)


@pytest.mark.parametrize(
    ("levels", "message"),
    [
        ([100.0, 200.0], "must start at 0 pL"),
        ([0.0, 300.0, 200.0], "level 2 (200 pL) is not above level 1 (300 pL)"),
        ([0.0, 500.0, 1000.0], "above controller.v_max_pl (937.5 pL)"),
        ({"volume_pl": -1, "max_drops": 3}, "volume_pl"),
    ],
)
def test_bad_drop_levels_are_refused_naming_the_field(levels, message) -> None:
    with pytest.raises(ConfigError) as err:
        parse_job({"plant": {"printer": {"drop_levels_pl": levels}}})
    assert "drop_levels_pl" in str(err.value) and message in str(err.value)


def test_printer_ready_bitmaps_round_trip(tmp_path) -> None:
    """The PNG's level indices, read back with the sidecar, give what the plant printed."""
    from inkjet.plant import bitmaps
    from inkjet.printing.closed_loop import run_job
    from inkjet.printing.results import write_results

    job = JobConfig.model_validate(
        {
            "grid": {"nx": 14, "ny": 9},
            "part": {"layers": 2},
            "model": {"path": "serpentine"},
            "controller": {"regions": [2, 1], "horizon": 2},
            "plant": {"printer": {"drop_levels_pl": {"volume_pl": 39.0625, "max_drops": 24}}},
        }
    )
    runs = run_job(job)
    write_results(tmp_path, job, runs, Grid(14, 9))
    plant = Plant.from_job(job)
    for kind, run in runs.items():
        for record in run.layers:
            png = tmp_path / kind / f"layer_{record.layer:03d}_levels.png"
            indices, sidecar = bitmaps.read(png)
            assert indices.dtype == np.int64 and indices.max() <= 24
            assert sidecar["layer"] == record.layer and sidecar["path"] == "serpentine"
            assert (sidecar["nx"], sidecar["ny"]) == (14, 9) and len(sidecar["levels_pl"]) == 25
            printed = plant.printer.printed_volumes(record.pattern)
            np.testing.assert_array_equal(bitmaps.volumes(png), Grid(14, 9).to_map(printed))
            with np.load(tmp_path / kind / f"layer_{record.layer:03d}.npz") as stored:
                # what was jetted, on the levels, beside the continuous command
                np.testing.assert_array_equal(stored["jetted"], Grid(14, 9).to_map(printed))
                assert np.isin(stored["jetted"], sidecar["levels_pl"]).all()
                if kind != "ol":  # open loop's nominal drops are on the levels already
                    assert not np.isin(stored["pattern"], sidecar["levels_pl"]).all()
