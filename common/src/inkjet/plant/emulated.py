"""The emulated plant: the printer and scanner of :mod:`inkjet.plant.printer` and
:mod:`inkjet.plant.scanner` on one true height map, as the plant-sim and ``inkjet print``
run them."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from inkjet.config import JobConfig
from inkjet.job import build_library, job_grid
from inkjet.model.flow import link_flowability
from inkjet.model.library import DropletLibrary
from inkjet.model.path import printing_path
from inkjet.plant.printer import Printer
from inkjet.plant.scanner import Scanner


@dataclass
class Plant:
    """The emulated printer and scanner with the true height map they share."""

    printer: Printer
    scanner: Scanner
    heights: np.ndarray

    @classmethod
    def from_job(cls, job: JobConfig, library: DropletLibrary | None = None) -> Plant:
        grid = job_grid(job)
        lib_config = job.plant.library
        printer = Printer.from_config(
            job.plant.printer,
            grid=grid,
            path=printing_path(job.model.path, grid),
            flowability=link_flowability(grid, job.model.flowability),
            flow_radius=job.model.flow_radius,
            library=library or build_library(job),
            placement_sigma=lib_config.placement_sigma,
            seed=job.seed,
        )
        return cls(
            printer=printer,
            scanner=Scanner(grid, job.plant.scanner, job.seed),
            heights=np.zeros(grid.n),
        )

    def print_layer(
        self, pattern: np.ndarray, layer: int, patience: float | None = None
    ) -> np.ndarray:
        """Print layer ``layer`` with droplet volumes ``pattern`` (pL by node); return the scan.

        ``patience`` is how long a real printer may be waited for (:mod:`inkjet.plant.bridge`);
        the emulator never waits.
        """
        self.heights = self.printer.print_layer(self.heights, pattern, layer)
        return self.scanner.scan(self.heights, layer)
