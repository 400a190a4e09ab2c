"""The paper's Tables I and II: tracking ‖e‖₂ and per-layer solve time for OL, CMPC and DMPC.

Every cell prints the T-shape job (5 layers of 0.03 mm) on an n × n grid with one controller
and horizon, in its own spawned process, so a cell that exceeds the time budget is stopped
and marked instead of hanging the whole reproduction; its first layers' times, reported as
they finish, still give its time per layer. ``jobs`` cells run at a time (one per core).
All cells of one size share the seed, hence the same printer and scanner draws. DMPC uses
about 20 × 20 nodes per region and the paper's Barzilai–Borwein step (eq. 19,
``controller.dual_step: bb``), so its iterations are the paper's algorithm's.
"""

from __future__ import annotations

import json
import math
import multiprocessing
import os
import platform
import queue
import sys
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from datetime import date
from pathlib import Path
from typing import TYPE_CHECKING, Any

from inkjet.config import JobConfig

if TYPE_CHECKING:
    from inkjet.printing.closed_loop import LayerRecord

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
    layer_seconds: list[float] = field(default_factory=list)  # as the layers finished

    @property
    def seconds_per_layer(self) -> float | None:
        """The mean over all layers, or over the layers done when the budget ran out."""
        if self.status == "done":
            return self.mean_seconds
        if self.layer_seconds:
            return sum(self.layer_seconds) / len(self.layer_seconds)
        return None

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
            "controller": {
                "kind": kind,
                "horizon": horizon or 1,
                "regions": [side, side],
                "dual_step": "bb",
            },
        }
    )


def _run_cell(job_data: dict[str, Any], results: multiprocessing.Queue[Any]) -> None:
    """Child process: print the cell's job, reporting each layer's time, then its figures."""
    from inkjet.printing.closed_loop import run_job

    def on_layer(kind: str, record: LayerRecord) -> None:
        results.put({"layer_seconds": record.seconds})

    try:
        run = run_job(JobConfig.model_validate(job_data), on_layer)[job_data["controller"]["kind"]]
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
    results: multiprocessing.Queue[Any] = context.Queue()
    job = cell_job(cell.size, cell.kind, cell.horizon, seed)
    process = context.Process(target=_run_cell, args=(job.model_dump(mode="json"), results))
    process.start()
    deadline = time.monotonic() + budget_seconds
    while True:
        try:
            outcome = results.get(timeout=max(0.0, deadline - time.monotonic()))
        except queue.Empty:
            outcome = {"status": "over budget"}
            process.terminate()
            break
        if "layer_seconds" not in outcome:
            break
        cell.layer_seconds.append(outcome["layer_seconds"])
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
    jobs: int = 1  # cells at a time

    def check(self) -> None:
        if any(s < 2 for s in self.sizes):
            raise ValueError(f"--size must be ≥ 2 nodes, got {self.sizes}")
        if any(h < 1 for h in self.horizons):
            raise ValueError(f"--horizon must be ≥ 1, got {self.horizons}")
        if self.budget_seconds <= 0:
            raise ValueError(f"--budget must be > 0 seconds, got {self.budget_seconds}")
        if self.jobs < 1:
            raise ValueError(f"--jobs must be ≥ 1, got {self.jobs}")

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
        from inkjet.printing.plots import timing_figure

        out.mkdir(parents=True, exist_ok=True)
        started = time.perf_counter()

        def one(cell: Cell) -> Cell:
            run_cell(cell, self.seed, self.budget_seconds)
            if on_cell:
                on_cell(f"{cell.label}: {cell.status}")
            return cell

        # the slowest cells first, so two at a time finish together
        order = sorted(self.cells(), key=lambda c: -(c.size**2 * (c.horizon or 0)))
        with ThreadPoolExecutor(self.jobs) as pool:
            cells = list(pool.map(one, order))
        tables = self.markdown(cells, time.perf_counter() - started)
        (out / "tables.md").write_text(tables)
        (out / "cells.json").write_text(json.dumps([asdict(c) for c in cells], indent=2))
        times = {
            kind: {
                h: [self._find(cells, s, kind, h).seconds_per_layer for s in self.sizes]
                for h in self.horizons
            }
            for kind in ("cmpc", "dmpc")
        }
        partial = {
            (c.kind, c.horizon, c.size)
            for c in cells
            if c.status == "over budget" and c.layer_seconds
        }
        timing_figure(
            self.sizes, times, self.horizons, self.budget_seconds / LAYERS,
            out / "timing.png", partial,
        )  # fmt: skip
        return tables

    @staticmethod
    def _find(cells: list[Cell], size: int, kind: str, horizon: int | None) -> Cell:
        return next(c for c in cells if (c.size, c.kind, c.horizon) == (size, kind, horizon))

    def _value(self, cell: Cell, attribute: str, digits: int) -> str:
        if cell.status == "over budget":
            if attribute == "mean_seconds" and cell.layer_seconds:
                done = len(cell.layer_seconds)
                return f"{cell.seconds_per_layer:.{digits}f} ({done} of {LAYERS} layers)†"
            return f"> {self.budget_seconds:g} s†"
        if cell.status != "done":
            return "failed"
        return f"{getattr(cell, attribute):.{digits}f}"

    def _growth(self, cells: list[Cell]) -> list[str]:
        """CMPC / DMPC per cell, and the exponent of time per layer in nodes per column."""
        hs = self.horizons
        lines = [
            "",
            "## CMPC / DMPC time per layer, and how each grows",
            "",
            "Ratio per cell; last row: the exponent b of a least-squares fit "
            "time ≈ a · nodes^b over the sizes with a figure.",
            "",
            "| n | " + " | ".join(f"CMPC/DMPC N={h}" for h in hs) + " |",
            "|---" * (1 + len(hs)) + "|",
        ]
        for s in self.sizes:
            row = []
            for h in hs:
                c, d = (self._find(cells, s, k, h).seconds_per_layer for k in ("cmpc", "dmpc"))
                row.append(f"{c / d:.3g} ×" if c and d else "—")
            lines.append(f"| {s} | " + " | ".join(row) + " |")
        lines += [
            "",
            "| growth | " + " | ".join(f"N={h}" for h in hs) + " |",
            "|---" * (1 + len(hs)) + "|",
        ]
        for kind in ("cmpc", "dmpc"):
            row = []
            for h in hs:
                points = [
                    (s * s, t)
                    for s in self.sizes
                    if (t := self._find(cells, s, kind, h).seconds_per_layer)
                ]
                row.append(f"nodes^{fitted_exponent(points):.2f}" if len(points) > 1 else "—")
            lines.append(f"| {kind.upper()} | " + " | ".join(row) + " |")
        return lines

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
        lines += self._growth(cells)
        lines += [
            "",
            f"† over the budget of {self.budget_seconds:g} s per cell: the time per layer of "
            "the layers done by then, no tracking figure.",
        ]
        return "\n".join(lines) + "\n"


def fitted_exponent(points: Sequence[tuple[float, float]]) -> float:
    """b of the least-squares line log t = log a + b log nodes through ``points``."""
    xs = [math.log(n) for n, _ in points]
    ys = [math.log(t) for _, t in points]
    mx, my = sum(xs) / len(xs), sum(ys) / len(ys)
    return sum((x - mx) * (y - my) for x, y in zip(xs, ys, strict=True)) / sum(
        (x - mx) ** 2 for x in xs
    )


QUICK = Reproduction(sizes=[40, 60], horizons=[1, 3, 5], budget_seconds=60.0)
