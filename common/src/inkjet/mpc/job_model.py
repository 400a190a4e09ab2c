"""The controller's model of a job: grid, path, part, regions, the layer QP and the sweeps."""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from inkjet.config import JobConfig
from inkjet.job import build_library, job_grid, model_stencil
from inkjet.model.droplet import PICOLITRE_MM3, Footprints, place
from inkjet.model.flow import FlowModel, LiftedModel, lift, link_flowability
from inkjet.model.grid import Grid
from inkjet.model.halo import measure_halos
from inkjet.model.library import DropletLibrary
from inkjet.model.parts import Part, load_part
from inkjet.model.path import printing_path
from inkjet.model.regions import Region, partition
from inkjet.model.sweep import PRECISIONS, Droplets, Sweep
from inkjet.model.tiles import Halo, Halos, Tile
from inkjet.model.tiling import RegionGrid, Tiling, pick_tiling
from inkjet.mpc.problem import LayerInputs, LayerQP, MPCProblem, Weights
from inkjet.plant.bitmaps import LevelBitmap


@dataclass
class ControlModel:
    """The controller's view of a job: grid, path, part, regions, QP settings and the model.

    Building it is cheap at any grid size: the model is the step model itself, applied by
    sweeps (:meth:`operator`) on whatever tile of the grid a process holds. Only the
    centralized controller needs 𝒜 and ℬ as matrices (:attr:`lifted`), built on first use.

    The model droplet is the library's mean droplet (paper §V): its mean shape, scaled by the
    mean volume factor, so ℬ predicts what an average droplet does — or, once fitted to a
    printer (:mod:`inkjet.calibration.fit`), ``model.droplet_width`` and ``model.volume_gain``.
    """

    job: JobConfig
    grid: Grid
    path: np.ndarray
    part: Part
    regions: list[Region]
    qp: LayerQP
    stencil: np.ndarray
    volume_factor: float

    @property
    def layer_height(self) -> float:
        return self.job.part.layer_height_mm

    def reference(self, layers: int, nodes: np.ndarray | slice | None = None) -> np.ndarray:
        """Desired heights (mm, by node) after ``layers`` layers: the layer height times
        how many of them cover the node; on ``nodes`` only, if given."""
        return self.layer_height * self.part.covered(layers, nodes)

    def references(self, layer: int, tile: Tile | None = None) -> np.ndarray:
        """r_0 … r_N for printing layer ``layer`` (0-based): h_d after ``layer + i`` layers.

        On ``tile``'s nodes only (tile-local order), if given. The prediction runs past the
        last layer as if printing went on (the last slice repeating), which keeps r and ū
        consistent.
        """
        where = None if tile is None else tile.nodes  # a tile's only: a worker's memory
        return np.stack([self.reference(layer + i, where) for i in range(self.qp.horizon + 1)])

    def open_loop_pattern(self, layer: int, nodes: np.ndarray | slice | None = None) -> np.ndarray:
        """The pre-planned pattern of ``layer``: the nominal volume on its footprint (pL);
        on ``nodes`` only, if given."""
        c = self.job.controller
        footprint = self.part.footprint(layer)
        footprint = footprint if nodes is None else footprint[nodes]
        return np.clip(footprint * self.job.nominal_volume_pl, c.v_min_pl, c.v_max_pl)

    def input_references(self, layer: int, nodes: np.ndarray | slice | None = None) -> np.ndarray:
        """ū_0 … ū_{N−1} for printing ``layer``: the open-loop patterns ahead (N, nodes)."""
        return np.stack([self.open_loop_pattern(layer + i, nodes) for i in range(self.qp.horizon)])

    def droplets(self) -> Droplets:
        return Droplets.uniform(self.stencil, self.path, self.volume_factor)

    @cached_property
    def flowability(self) -> np.ndarray:
        """K of every link: the job's square-grid K weighted by the pitches (eq. 3)."""
        return link_flowability(self.grid, self.job.model.flowability)

    def operator(self, tile: Tile) -> Sweep:
        """𝒜 and ℬ on ``tile`` in the QP's scaled units (layer heights, nominal volumes), in
        the controller's sweep precision."""
        m = self.job.model
        scale = PICOLITRE_MM3 / self.grid.cell_area * self.qp.volume_scale
        dtype = PRECISIONS[self.job.controller.sweep_precision]
        return Sweep(
            tile, self.path, self.flowability, m.flow_radius, self.droplets(), scale, dtype
        )

    @cached_property
    def _one_layer(self) -> Sweep:
        """𝒜 and ℬ on the whole grid in mm and pL: one layer as the printer should print it."""
        m = self.job.model
        scale = PICOLITRE_MM3 / self.grid.cell_area
        tile = Tile.whole(self.grid)
        return Sweep(tile, self.path, self.flowability, m.flow_radius, self.droplets(), scale)

    def predict(self, heights: np.ndarray, volumes: np.ndarray) -> np.ndarray:
        """The model's heights (mm by node) after ``volumes`` (pL by node) are jetted on
        ``heights``: ĥ = 𝒜 h + ℬ u for one layer (:mod:`inkjet.calibration.check`)."""
        return self._one_layer.forward(heights[:, None], volumes[:, None])[:, 0]

    @cached_property
    def bitmap(self) -> LevelBitmap | None:
        """The printer-ready layers of a head with drop levels; None for any volume."""
        return LevelBitmap.of(self.job)

    def jetted(self, pattern: np.ndarray) -> np.ndarray:
        """What the head jets for the command ``pattern`` (pL by node): on its drop levels."""
        bitmap = self.bitmap
        return np.clip(pattern, 0.0, None) if bitmap is None else bitmap.jetted(pattern)

    @cached_property
    def halos(self) -> Halos:
        """How far each sweep reaches past a tile's own nodes (see :mod:`inkjet.model.halo`)."""
        m = self.job.model

        def probe(grid: Grid, tile: Tile) -> Sweep:
            path = printing_path(m.path, grid)
            droplets = Droplets.uniform(self.stencil, path, self.volume_factor)
            k = link_flowability(grid, m.flowability)
            return Sweep(tile, path, k, m.flow_radius, droplets, 1.0)

        return measure_halos(probe, self.grid)

    @property
    def halo(self) -> Halo:
        """The halo of a share's tile: the sweeps' reaches chained (:meth:`Halos.chained`)."""
        return self.halos.chained

    @cached_property
    def region_grid(self) -> RegionGrid:
        return RegionGrid.of(self.grid, *self.job.controller.regions)

    def tiling(self, workers: int) -> Tiling:
        """``controller.tiles`` if the job names one, else the best for ``workers`` workers."""
        forced = self.job.controller.tiles
        return Tiling(*forced) if forced else pick_tiling(self.region_grid, workers, self.halo)

    def tiles(self, workers: int) -> list[list[int]]:
        """The regions of each tile of the tiling for ``workers`` workers, row-major."""
        return self.region_grid.tiles(self.tiling(workers))

    @cached_property
    def lifted(self) -> LiftedModel:
        """𝒜 and ℬ as sparse matrices (eq. 6), for the centralized controller."""
        m = self.job.model
        flow = FlowModel(self.grid, self.path, self.flowability, m.flow_radius)
        footprints = place(self.grid, self.path, self.stencil)
        footprints = Footprints(footprints.nodes, footprints.heights * self.volume_factor)
        return lift(flow, footprints, m.lift_tolerance)

    @cached_property
    def problem(self) -> MPCProblem:
        """The layer QP with explicit matrices (eqs. 12–15), for the centralized controller."""
        qp = self.qp
        return MPCProblem(
            self.lifted, qp.horizon, qp.weights, qp.v_min, qp.v_max, qp.v_nominal, qp.layer_height
        )

    def layer_inputs(self, measured: np.ndarray, layer: int) -> LayerInputs:
        """What a controller reads to print layer ``layer`` (0-based) on the measured heights."""
        return LayerInputs(measured, self.references(layer), self.input_references(layer))


def build_control_model(job: JobConfig, library: DropletLibrary | None = None) -> ControlModel:
    """The job's grid, path, part, partition and model droplet; no operator is built here."""
    grid = job_grid(job)
    library = library or build_library(job)
    c = job.controller
    return ControlModel(
        job=job,
        grid=grid,
        path=printing_path(job.model.path, grid),
        part=load_part(job.part.shape, grid, job.part.layers, job.part.layer_height_mm),
        regions=partition(grid, *c.regions),
        qp=LayerQP(
            c.horizon,
            Weights(c.q, c.p, c.r),
            c.v_min_pl,
            c.v_max_pl,
            job.nominal_volume_pl,
            job.part.layer_height_mm,
        ),
        stencil=model_stencil(job, library),
        volume_factor=job.model.volume_gain or library.mean_volume_factor(),
    )
