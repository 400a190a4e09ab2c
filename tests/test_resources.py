"""A job too large for this machine is refused before anything is allocated, naming the grid
and the memory it would need; one that fits is not."""

from __future__ import annotations

from pathlib import Path

from inkjet.cli import app
from inkjet.config import JobConfig
from inkjet.resources import memory_refusal, print_bytes
from typer.testing import CliRunner

HUGE = {"grid": {"nx": 1_000_000_000, "ny": 60}}


def test_the_estimate_grows_with_the_grid_and_the_horizon() -> None:
    small, large = JobConfig(), JobConfig.model_validate({"grid": {"nx": 600, "ny": 600}})
    assert print_bytes(large) == 100 * print_bytes(small)
    short = JobConfig.model_validate({"controller": {"horizon": 1}})
    assert print_bytes(short) < print_bytes(small)


def test_a_job_that_does_not_fit_is_refused_naming_the_grid_and_the_memory() -> None:
    job = JobConfig.model_validate(HUGE)
    refusal = memory_refusal(job, available=16 * 2**30)
    assert refusal.startswith("grid.nx × grid.ny: 1000000000 × 60 is 60,000,000,000 nodes")
    assert "16.0 GiB available" in refusal and "inkjet submit" in refusal
    assert memory_refusal(JobConfig(), available=16 * 2**30) == ""
    tight = print_bytes(JobConfig())
    assert memory_refusal(JobConfig(), available=tight) == ""
    assert memory_refusal(JobConfig(), available=tight - 1) != ""


def test_validate_and_print_refuse_it_without_a_traceback(tmp_path: Path) -> None:
    path = tmp_path / "huge.yaml"
    path.write_text("grid: {nx: 1000000000, ny: 60}\n")
    for command in (["validate", str(path)], ["print", str(path), "--out", str(tmp_path / "r")]):
        result = CliRunner().invoke(app, command)
        assert result.exit_code == 2, result.output
        assert "60,000,000,000 nodes" in result.output and "Traceback" not in result.output
    assert not (tmp_path / "r").exists()
