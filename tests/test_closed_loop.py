"""Closed-loop printing end to end in one process, and the ``inkjet`` command line."""

import json
from pathlib import Path

import numpy as np
import pytest
from inkjet.cli import app
from inkjet.cli.local import controller_overrides
from inkjet.config import parse_job
from inkjet.job import job_grid
from inkjet.printing.closed_loop import run_job
from inkjet.printing.results import read_layer, write_results
from typer.testing import CliRunner

SMALL = {
    "grid": {"nx": 20, "ny": 20},
    "part": {"layers": 3},
    "controller": {"horizon": 2, "regions": [2, 2]},
}


@pytest.fixture(scope="module")
def small_runs() -> dict:
    runs = {}
    for kind in ("cmpc", "dmpc"):
        job = parse_job(
            {**SMALL, "controller": {**SMALL["controller"], "kind": kind, "tolerance": 1e-6}}
        )
        runs.update(run_job(job))
    return runs


def test_closed_loop_tracks_better_than_open_loop(small_runs: dict) -> None:
    ol = small_runs["ol"].tracking_error()
    for kind in ("cmpc", "dmpc"):
        assert small_runs[kind].tracking_error() < 0.95 * ol


def test_dmpc_tracks_like_cmpc(small_runs: dict) -> None:
    cmpc, dmpc = small_runs["cmpc"].tracking_error(), small_runs["dmpc"].tracking_error()
    assert abs(dmpc - cmpc) <= 0.01 * cmpc


def test_printed_volume_matches_the_droplets_sent() -> None:
    """The plant keeps mass: printed volume = Σ pattern × the drawn droplets' volume factors."""
    from inkjet.plant.emulated import Plant

    job = parse_job(SMALL)
    plant = Plant.from_job(job)
    grid = job_grid(job)
    pattern = np.random.default_rng(1).uniform(0, 900, grid.n)
    plant.print_layer(pattern, 0)
    factors = plant.printer.library.volume_factors[plant.printer.draws(0).droplets]
    sent = pattern[plant.printer.path] @ factors * 1e-6
    assert plant.heights.sum() * grid.cell_area == pytest.approx(sent, rel=1e-12)


def test_results_directory(small_runs: dict, tmp_path: Path) -> None:
    job = parse_job(SMALL)
    metrics = write_results(tmp_path, job, small_runs, job_grid(job))
    assert (tmp_path / "final_profile.png").stat().st_size > 10_000
    stored = json.loads((tmp_path / "metrics.json").read_text())
    assert stored["dmpc"]["tracking_error_l2_mm"] == pytest.approx(
        small_runs["dmpc"].tracking_error()
    )
    assert metrics["dmpc"]["improvement_over_ol"] > 0
    record = read_layer(tmp_path, "dmpc", 2)
    np.testing.assert_array_equal(record.pattern, small_runs["dmpc"].layers[2].pattern)
    assert parse_job(__import__("yaml").safe_load((tmp_path / "job.yaml").read_text())) == job


def test_cli_print_writes_results(tmp_path: Path) -> None:
    job_file = tmp_path / "job.yaml"
    job_file.write_text(json.dumps(SMALL))
    result = CliRunner().invoke(
        app, ["print", str(job_file), "--out", str(tmp_path / "out"), "--layers", "2"]
    )
    assert result.exit_code == 0, result.output
    assert (tmp_path / "out" / "dmpc" / "layer_001.npz").exists()
    assert "below open loop" in result.output


def test_a_job_with_a_pitch_per_axis_validates_and_prints(tmp_path: Path) -> None:
    job_file = tmp_path / "tray.yaml"
    tray = {"grid": {"nx": 12, "ny": 10, "pitch_mm": [0.0423, 0.0847]}, "part": {"layers": 2}}
    job_file.write_text(json.dumps({**tray, "controller": {"horizon": 1, "regions": [2, 2]}}))
    checked = CliRunner().invoke(app, ["validate", str(job_file)])
    assert checked.exit_code == 0, checked.output
    out = tmp_path / "out"
    printed = CliRunner().invoke(app, ["print", str(job_file), "--out", str(out)])
    assert printed.exit_code == 0, printed.output
    record = read_layer(out, "dmpc", 1)
    assert record.heights.shape == (120,) and np.isfinite(record.heights).all()
    assert "below open loop" in printed.output
    for bad in ([0, 1], [1], "a"):
        job_file.write_text(json.dumps({"grid": {"pitch_mm": bad}}))
        checked = CliRunner().invoke(app, ["validate", str(job_file)])
        said = " ".join(checked.output.split())
        assert checked.exit_code == 2 and "grid.pitch_mm: " in said, checked.output
        assert "[x, y]" in said or "> 0 and ≤ 10 mm" in said  # printed as written


def test_validate_opens_the_droplet_library_as_print_does(tmp_path: Path) -> None:
    """A job whose library file is corrupt, or holds the wrong arrays, is not valid."""
    corrupt, wrong = tmp_path / "corrupt.npz", tmp_path / "wrong.npz"
    corrupt.write_bytes(b"not an npz archive")
    np.savez(wrong, something_else=np.zeros(3))
    for library in (corrupt, wrong):
        job_file = tmp_path / f"{library.stem}.yaml"
        job_file.write_text(json.dumps({"plant": {"library": {"source": str(library)}}}))
        checked = CliRunner().invoke(app, ["validate", str(job_file)])
        printed = CliRunner().invoke(app, ["print", str(job_file), "--layers", "1"])
        assert checked.exit_code == printed.exit_code == 2, checked.output
        said = "".join(checked.output.split())  # rich wraps long paths anywhere
        assert "isnotavalidjob" in said and library.name in said
        assert "Traceback" not in checked.output + printed.output


def test_an_empty_job_file_is_an_error_that_says_so(tmp_path: Path) -> None:
    empty = tmp_path / "empty.yaml"
    empty.write_text("\n# nothing but a comment\n")
    result = CliRunner().invoke(app, ["validate", str(empty)])
    assert result.exit_code == 2 and "is empty" in " ".join(result.output.split())
    defaults = tmp_path / "defaults.yaml"
    defaults.write_text("{}\n")
    assert CliRunner().invoke(app, ["validate", str(defaults)]).exit_code == 0


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["print", "--nx", "1"], "grid.nx: Input should be greater than or equal to 2"),
        (["print", "--shape", "missing.png"], "part.shape: no mask file at missing.png"),
        (["validate", "nowhere.yaml"], "cannot read it"),
        (["reproduce", "--size", "1"], "--size must be ≥ 2"),
    ],
)
def test_cli_bad_input_is_a_message_not_a_traceback(args: list[str], message: str) -> None:
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 2
    assert message in " ".join(result.output.split())
    assert "Traceback" not in result.output


def test_a_controller_of_ones_own_is_a_custom_kind_with_its_class() -> None:
    assert controller_overrides("mymodule:MyController") == {
        "controller.kind": "custom",
        "controller.class": "mymodule:MyController",
    }
    assert controller_overrides("cmpc") == {"controller.kind": "cmpc"}
    assert controller_overrides(None) == {"controller.kind": None}
    result = CliRunner().invoke(app, ["print", "--controller", "neither"])
    assert result.exit_code == 2 and "module:Class" in result.output
