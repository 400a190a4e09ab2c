"""The reproduction's bookkeeping: tables from tiny cells run two at a time, partial cells,
the fitted growth exponent, and DMPC cells on the paper's BB step."""

from __future__ import annotations

from pathlib import Path

import pytest
from inkjet.printing.reproduce import Cell, Reproduction, cell_job, fitted_exponent


def test_a_tiny_reproduction_writes_its_tables_and_plot(tmp_path: Path) -> None:
    plan = Reproduction(sizes=[8, 10], horizons=[1, 2], budget_seconds=120, jobs=2)
    tables = plan.run(tmp_path)
    assert (tmp_path / "timing.png").stat().st_size > 0
    assert "| 8 |" in tables and "| 10 |" in tables and "CMPC/DMPC N=2" in tables
    assert "nodes^" in tables and "failed" not in tables and "budget of 120 s" in tables


def test_the_tables_dmpc_is_the_paper_s_bb_step_whatever_the_default() -> None:
    assert cell_job(40, "dmpc", 5, seed=0).controller.dual_step == "bb"


def test_a_cell_over_budget_keeps_the_time_of_its_layers_done() -> None:
    cell = Cell(40, "cmpc", 5, status="over budget", layer_seconds=[10.0, 14.0])
    assert cell.seconds_per_layer == pytest.approx(12.0)
    assert Cell(40, "cmpc", 5, status="over budget").seconds_per_layer is None
    plan = Reproduction(budget_seconds=60)
    assert plan._value(cell, "mean_seconds", 1) == "12.0 (2 of 5 layers)†"
    assert plan._value(cell, "error_l2_mm", 3) == "> 60 s†"


def test_the_fitted_exponent_recovers_a_power_law() -> None:
    points = [(n, 3.0 * n**1.7) for n in (100, 400, 1600, 6400)]
    assert fitted_exponent(points) == pytest.approx(1.7)
