"""From a job config to the objects that run it: the controller's model and the plant.

Both sides are built from the same config and the same seeded droplet library, so every
process that builds them — one process, or a coordinator, workers and a plant-sim on
different hosts — gets bit-identical matrices and random draws.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from inkjet.config import JobConfig
from inkjet.droplet import place
from inkjet.grid import Grid
from inkjet.library import DropletLibrary
from inkjet.model import FlowModel, LiftedModel, lift
from inkjet.mpc.problem import LayerData, MPCProblem, Weights
from inkjet.parts import part_mask
from inkjet.path import printing_path
from inkjet.printer import Printer
from inkjet.regions import Region, partition
from inkjet.scanner import Scanner

LIBRARY_STREAM = 0x11B
"""Seed word of the synthetic droplet library's draws, apart from the per-layer streams."""


def job_grid(job: JobConfig) -> Grid:
    return Grid(job.grid.nx, job.grid.ny, job.grid.pitch_mm)


def build_library(job: JobConfig) -> DropletLibrary:
    """The job's droplet library: synthetic from (seed, LIBRARY_STREAM), or loaded from file."""
    rng = np.random.default_rng([job.seed, 0, LIBRARY_STREAM])
    return DropletLibrary.from_config(job.plant.library, job.grid.pitch_mm, rng)


@dataclass
class ControlModel:
    """The controller's view of a job: lifted model, MPC problem, regions and references.

    The model droplet is the library's mean droplet (paper §V): its mean shape, scaled by the
    mean volume factor, so ℬ predicts what an average droplet does.
    """

    job: JobConfig
    grid: Grid
    path: np.ndarray
    mask: np.ndarray
    lifted: LiftedModel
    problem: MPCProblem
    regions: list[Region]

    @property
    def layer_height(self) -> float:
        return self.job.part.layer_height_mm

    def reference(self, layers: int) -> np.ndarray:
        """Desired heights (mm, by node) after ``layers`` layers: h_d = L · layer height."""
        return layers * self.layer_height * self.mask

    def open_loop_pattern(self) -> np.ndarray:
        """The pre-planned pattern: the nominal volume on the part's footprint (pL, by node)."""
        c = self.job.controller
        return np.clip(self.mask * self.job.nominal_volume_pl, c.v_min_pl, c.v_max_pl)

    def layer_data(self, measured: np.ndarray, layer: int) -> LayerData:
        """The QP data for printing layer ``layer`` (0-based) on the measured heights.

        References r_i = h_d after ``layer + i`` layers for i = 0…N; the prediction runs past
        the last layer as if printing went on, which keeps r and ū consistent.
        """
        big_n = self.problem.horizon
        references = np.stack([self.reference(layer + i) for i in range(big_n + 1)])
        u_ref = np.broadcast_to(self.open_loop_pattern(), (big_n, self.grid.n))
        return self.problem.layer_data(measured, references, u_ref)


def build_control_model(job: JobConfig, library: DropletLibrary | None = None) -> ControlModel:
    """Lift the step model along the path and set up the MPC problem and the partition."""
    grid = job_grid(job)
    path = printing_path(job.model.path, grid)
    library = library or build_library(job)
    flow = FlowModel(grid, path, job.model.flowability, job.model.flow_radius)
    stencil = library.mean_stencil() * library.mean_volume_factor()
    lifted = lift(flow, place(grid, path, stencil), job.model.lift_tolerance)
    c = job.controller
    problem = MPCProblem(
        lifted,
        c.horizon,
        Weights(c.q, c.p, c.r),
        c.v_min_pl,
        c.v_max_pl,
        job.nominal_volume_pl,
        job.part.layer_height_mm,
    )
    return ControlModel(
        job=job,
        grid=grid,
        path=path,
        mask=part_mask(job.part.shape, grid),
        lifted=lifted,
        problem=problem,
        regions=partition(grid, *c.regions),
    )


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
            flowability=job.model.flowability,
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

    def print_layer(self, pattern: np.ndarray, layer: int) -> np.ndarray:
        """Print layer ``layer`` with droplet volumes ``pattern`` (pL by node); return the scan."""
        self.heights = self.printer.print_layer(self.heights, pattern, layer)
        return self.scanner.scan(self.heights, layer)
