"""What a job's settings make before either side is built: its grid, its droplet library
and the model's droplet.

The controller's model (:mod:`inkjet.mpc.job_model`) and the emulated plant
(:mod:`inkjet.plant.emulated`) are built from the same config and the same seeded library,
so every process that builds them — one process, or a coordinator, workers and a plant-sim
on different hosts — gets bit-identical models and random draws.
"""

from __future__ import annotations

import numpy as np

from inkjet.config import JobConfig
from inkjet.model.droplet import spot_stencil
from inkjet.model.grid import Grid
from inkjet.model.library import DropletLibrary

LIBRARY_STREAM = 0x11B
"""Seed word of the synthetic droplet library's draws, apart from the per-layer streams."""


def job_grid(job: JobConfig) -> Grid:
    return Grid(job.grid.nx, job.grid.ny, *job.grid.pitch_xy)


def build_library(job: JobConfig) -> DropletLibrary:
    """The job's droplet library: synthetic from (seed, LIBRARY_STREAM), or loaded from file."""
    rng = np.random.default_rng([job.seed, 0, LIBRARY_STREAM])
    return DropletLibrary.from_config(job.plant.library, job.grid.pitch_xy, rng)


def model_stencil(job: JobConfig, library: DropletLibrary | None) -> np.ndarray:
    """The model droplet's shape: a Gaussian of ``model.droplet_width`` mean pitches (one, or
    one per axis; as fitted to a printer) on the library's stencil, else the library's mean
    droplet."""
    width = job.model.droplet_width
    if width is None:
        return (library or build_library(job)).mean_stencil()
    return spot_stencil(width, job.grid.pitch_xy, job.plant.library.stencil_radius)
