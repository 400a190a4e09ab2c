"""The paper's Tables I and II: tracking ‖e‖₂ and per-layer solve time for OL, CMPC and DMPC.

Every cell prints the T-shape job (5 layers of 0.03 mm) on an n × n grid with one controller
and horizon, in its own spawned process, so a cell that exceeds the time budget is stopped
and marked instead of hanging the whole reproduction. All cells of one size share the seed,
hence the same printer and scanner draws. DMPC uses about 20 × 20 nodes per region.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import platform
import queue
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from datetime import date
from pathlib import Path

from inkjet.config import JobConfig

NODES_PER_REGION_SIDE = 20
LAYERS = JobConfig().part.layers


@dataclass
class Cell:
    """One table cell: its job, and what came out (or why nothing did)."""

    size: int
    kind: str
    horizon: int | None
    error_l2_mm: float | None = None
    mean_seconds: float | None = None
    mean_iterations: float | None = None
    status: str = "pending"  # done, over budget, failed: <reason>

    @property
    def label(self) -> str:
        horizon = f" N={self.horizon}" if self.horizon else ""
        return f"{self.kind.upper()} n={self.size}{horizon}"


def cell_job(size: int, kind: str, horizon: int | None, seed: int) -> JobConfig:
    side = max(1, round(size / NODES_PER_REGION_SIDE))
    return JobConfig.model_validate(
        {
            "name": f"table-{kind}-{size}-{horizon}",
            "seed": seed,
            "compare_open_loop": False,
            "grid": {"nx": size, "ny": size},
            "controller": {"kind": kind, "horizon": horizon or 1, "regions": [side, side]},
        }
    )


def _run_cell(job_data: dict, results: multiprocessing.Queue) -> None:
    """Child process: print the cell's job and send back its figures."""
    from inkjet.closed_loop import run_job

    try:
        run = run_job(JobConfig.model_validate(job_data))[job_data["controller"]["kind"]]
        layers = run.metrics()["layers"]
        results.put(
            {
                "error_l2_mm": run.tracking_error(),
                "mean_seconds": sum(r["seconds"] for r in layers) / len(layers),
                "mean_iterations": sum(r["iterations"] for r in layers) / len(layers),
                "status": "done",
            }
        )
    except Exception as err:
        results.put({"status": f"failed: {err}"})


def run_cell(cell: Cell, seed: int, budget_seconds: float) -> Cell:
    context = multiprocessing.get_context("spawn")
    results: multiprocessing.Queue = context.Queue()
    job = cell_job(cell.size, cell.kind, cell.horizon, seed)
    process = context.Process(target=_run_cell, args=(job.model_dump(mode="json"), results))
    process.start()
    try:
        outcome = results.get(timeout=budget_seconds)
    except queue.Empty:
        outcome = {"status": "over budget"}
        process.terminate()
    process.join()
    for key, value in outcome.items():
        setattr(cell, key, value)
    return cell


@dataclass
class Reproduction:
    sizes: list[int] = field(default_factory=lambda: [40, 50, 60, 80, 100])
    horizons: list[int] = field(default_factory=lambda: [1, 3, 5])
    budget_seconds: float = 600.0
    seed: int = 0

    def check(self) -> None:
        if any(s < 2 for s in self.sizes):
            raise ValueError(f"--size must be ≥ 2 nodes, got {self.sizes}")
        if any(h < 1 for h in self.horizons):
            raise ValueError(f"--horizon must be ≥ 1, got {self.horizons}")
        if self.budget_seconds <= 0:
            raise ValueError(f"--budget must be > 0 seconds, got {self.budget_seconds}")

    def cells(self) -> list[Cell]:
        cells = []
        for size in self.sizes:
            cells.append(Cell(size, "ol", None))
            cells += [Cell(size, kind, h) for kind in ("cmpc", "dmpc") for h in self.horizons]
        return cells

    def cell_count(self) -> int:
        return len(self.sizes) * (1 + 2 * len(self.horizons))

    def run(self, out: Path, on_cell: Callable[[str], None] | None = None) -> str:
        """Run every cell, write tables.md, cells.json and timing.png; return the tables."""
        from inkjet.plots import timing_figure

        out.mkdir(parents=True, exist_ok=True)
        started = time.perf_counter()
        cells = []
        for cell in self.cells():
            cells.append(run_cell(cell, self.seed, self.budget_seconds))
            if on_cell:
                on_cell(f"{cell.label}: {cell.status}")
        tables = self.markdown(cells, time.perf_counter() - started)
        (out / "tables.md").write_text(tables)
        (out / "cells.json").write_text(json.dumps([asdict(c) for c in cells], indent=2))
        times = {
            kind: {
                h: [self._find(cells, s, kind, h).mean_seconds for s in self.sizes]
                for h in self.horizons
            }
            for kind in ("cmpc", "dmpc")
        }
        timing_figure(
            self.sizes, times, self.horizons, self.budget_seconds / LAYERS, out / "timing.png"
        )
        return tables

    @staticmethod
    def _find(cells: list[Cell], size: int, kind: str, horizon: int | None) -> Cell:
        return next(c for c in cells if (c.size, c.kind, c.horizon) == (size, kind, horizon))

    def _value(self, cell: Cell, attribute: str, digits: int) -> str:
        if cell.status == "over budget":
            return f"> {self.budget_seconds:g} s"
        if cell.status != "done":
            return "failed"
        return f"{getattr(cell, attribute):.{digits}f}"

    def markdown(self, cells: list[Cell], elapsed: float) -> str:
        hs = self.horizons
        head = " | ".join(f"{k} N={h}" for k in ("CMPC", "DMPC") for h in hs)
        lines = [
            "# Reproduction of Tables I and II",
            "",
            f"Measured {date.today().isoformat()} on {platform.node()} ({platform.machine()}, "
            f"{os.cpu_count()} cores, Python {platform.python_version()}) in "
            f"{elapsed / 60:.1f} min.",
            f"Command: `{' '.join(['inkjet', *sys.argv[1:]])}`; budget "
            f"{self.budget_seconds:g} s per cell, seed {self.seed}.",
            "",
            "## Table I — ‖e‖₂ (mm) of the final height map minus the reference",
            "",
            f"| n | OL | {head} |",
            "|---" * (2 + 2 * len(hs)) + "|",
        ]
        for s in self.sizes:
            row = [self._value(self._find(cells, s, "ol", None), "error_l2_mm", 3)]
            row += [
                self._value(self._find(cells, s, k, h), "error_l2_mm", 3)
                for k in ("cmpc", "dmpc")
                for h in hs
            ]
            lines.append(f"| {s} | " + " | ".join(row) + " |")
        for title, attribute, digits in (
            ("Table II — mean solve time per layer (s)", "mean_seconds", 2),
            (
                "Iterations per layer (CMPC: interior-point, DMPC: price updates)",
                "mean_iterations",
                1,
            ),
        ):
            lines += ["", f"## {title}", "", f"| n | {head} |", "|---" * (1 + 2 * len(hs)) + "|"]
            for s in self.sizes:
                row = [
                    self._value(self._find(cells, s, k, h), attribute, digits)
                    for k in ("cmpc", "dmpc")
                    for h in hs
                ]
                lines.append(f"| {s} | " + " | ".join(row) + " |")
        return "\n".join(lines) + "\n"


QUICK = Reproduction(sizes=[40, 60], horizons=[1, 3, 5], budget_seconds=60.0)
