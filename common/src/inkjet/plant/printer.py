"""The printer emulation: the plant the controllers print on (paper §V).

Every time step fires one droplet drawn at random from the droplet library, placed with a
random error, with volume = commanded volume × that droplet's volume factor; the liquid then
flows by the step model with a flowability ``flowability_factor`` times the model's.

The random draws of layer L come from ``np.random.default_rng([seed, L])`` alone: they do not
depend on the commanded volumes, on earlier layers or on the controller, so open-loop and
MPC printing meet exactly the same droplets.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from inkjet.config import PrinterConfig
from inkjet.model.droplet import PICOLITRE_MM3
from inkjet.model.flow import UnstableFlowError, along_axes, check_stable
from inkjet.model.grid import AxisValue, Grid, nodes_per_mean_pitch
from inkjet.model.levels import as_array, diffuse
from inkjet.model.library import DropletLibrary
from inkjet.model.sweep import Droplets, Sweep, lane_storage, tile_links
from inkjet.model.tiles import Tile

STEPS_AT_ONCE = 1 << 16
"""Time steps a layer's emulation builds its droplets and sweep for at a time.

The path is one recursion, so running it a part after another on the same heights gives
the same bits; a step's stencil and sweep arguments take about 300 bytes, 1.8 GB for every
step of a 3000 × 2000 bed at once.
"""


@dataclass(frozen=True)
class LayerDraws:
    """The random part of one printed layer, in time-step order."""

    droplets: np.ndarray  # (n,) index into the library
    offsets: np.ndarray  # (n, 2) placement error (x, y) in nodes


@dataclass
class Printer:
    """The plant: prints a layer with random library droplets, placement error and true K.

    ``flowability`` is the controller model's K (scalar or per link, as
    :func:`inkjet.model.flow.link_flowability` gives it); the plant flows with
    ``flowability × flowability_factor``. ``placement_sigma`` is in mean pitches √(p_x p_y):
    the landing error is round in mm, so it spans more nodes along the finer axis.
    """

    grid: Grid
    path: np.ndarray
    flowability: float | np.ndarray
    flow_radius: int
    library: DropletLibrary
    placement_sigma: float
    seed: int
    flowability_factor: AxisValue = 1.2
    levels: np.ndarray | None = None  # the head's drop levels (pL); None: any volume
    plant_flowability: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.path = np.asarray(self.path, dtype=np.int64)
        if self.placement_sigma < 0:
            raise ValueError(
                f"placement_sigma must be ≥ 0 mean pitches, got {self.placement_sigma}"
            )
        if self.seed < 0:
            raise ValueError(f"seed must be ≥ 0, got {self.seed}")
        if self.flow_radius < 0:
            raise ValueError(f"flow_radius must be ≥ 0, got {self.flow_radius}")
        factor = along_axes(self.grid, self.flowability_factor)
        self.plant_flowability = np.asarray(self.flowability, dtype=float) * factor
        try:
            check_stable(self.grid, self.plant_flowability)
        except UnstableFlowError as err:
            raise UnstableFlowError(
                f"the printer's flowability K × flowability_factor "
                f"(factor {self.flowability_factor}) is unstable: {err}; lower "
                "flowability_factor or the model flowability"
            ) from err

    @classmethod
    def from_config(
        cls,
        config: PrinterConfig,
        *,
        grid: Grid,
        path: np.ndarray,
        flowability: float | np.ndarray,
        flow_radius: int,
        library: DropletLibrary,
        placement_sigma: float,
        seed: int,
    ) -> Printer:
        return cls(
            grid,
            path,
            flowability,
            flow_radius,
            library,
            placement_sigma,
            seed,
            flowability_factor=config.flowability_factor,
            levels=None if config.drop_levels_pl is None else as_array(config.drop_levels_pl),
        )

    def printed_volumes(self, u_by_node: np.ndarray) -> np.ndarray:
        """What the head jets for the command ``u`` (pL by node): on its levels, if any."""
        u = np.clip(np.asarray(u_by_node, dtype=float), 0.0, None)
        return u if self.levels is None else diffuse(u, self.levels, self.path)

    def draws(self, layer: int) -> LayerDraws:
        """The droplets and placement errors of ``layer``: a function of (seed, layer) only."""
        if layer < 0:
            raise ValueError(f"layer must be ≥ 0, got {layer}")
        rng = np.random.default_rng([self.seed, layer])
        n = self.grid.n
        droplets = rng.integers(self.library.count, size=n)
        sigma = self.placement_sigma * np.array(nodes_per_mean_pitch(self.grid.pitch_mm))
        offsets = rng.normal(0.0, 1.0, size=(n, 2))
        offsets *= sigma  # in place: a bed's offsets are a few hundred MB
        return LayerDraws(droplets=droplets, offsets=offsets)

    def droplets(self, layer: int, steps: slice = slice(None)) -> Droplets:
        """The droplets of ``layer``'s time steps ``steps``, in order: stencil, landing node,
        volume factor.

        The rounded placement error moves the centre node (clipped to the grid); the
        remaining sub-pitch part shifts the stencil.
        """
        return self._droplets(self.draws(layer), steps)

    def _droplets(self, draws: LayerDraws, steps: slice) -> Droplets:
        chosen, offsets = draws.droplets[steps], draws.offsets[steps]
        whole = np.rint(offsets)
        stencils = self.library.shifted_stencils(chosen, offsets - whole)
        ix, iy = self.grid.coords(self.path[steps])
        cx = np.clip(ix + whole[:, 0].astype(np.int64), 0, self.grid.nx - 1)
        cy = np.clip(iy + whole[:, 1].astype(np.int64), 0, self.grid.ny - 1)
        return Droplets(
            stencils=stencils,
            stencil_of=np.arange(chosen.size),
            centres=self.grid.node(cx, cy),
            factors=self.library.volume_factors[chosen],
        )

    def print_layer(self, h: np.ndarray, u_by_node: np.ndarray, layer: int) -> np.ndarray:
        """Print layer ``layer`` on height map ``h`` (mm, by node) with volumes ``u`` (pL, by node).

        Negative commands are printed as no droplet (a nozzle cannot take liquid away); with
        drop levels the command is first put on them (:func:`inkjet.model.levels.diffuse`).
        """
        n = self.grid.n
        h = np.asarray(h, dtype=float)
        u = np.asarray(u_by_node, dtype=float)
        if h.shape != (n,) or u.shape != (n,):
            raise ValueError(f"h and u_by_node must have shape ({n},), got {h.shape}, {u.shape}")
        if not (np.isfinite(h).all() and np.isfinite(u).all()):
            raise ValueError("h and u_by_node must be finite")
        u = self.printed_volumes(u)
        draws, scale = self.draws(layer), PICOLITRE_MM3 / self.grid.cell_area
        tile = Tile.whole(self.grid)
        links = tile_links(tile, self.plant_flowability)  # once: the parts share them
        state = lane_storage(n, 1)
        state[:, 0] = h
        for first in range(0, self.path.size, STEPS_AT_ONCE):
            steps = slice(first, first + STEPS_AT_ONCE)
            droplets = self._droplets(draws, steps)
            sweep = Sweep(tile, self.path[steps], links, self.flow_radius, droplets, scale)
            sweep.forward(state, u[:, None], overwrite=True)
        return state[:, 0].copy()
