"""Job configuration: every setting of a print job, validated before anything runs.

A job is a YAML (or JSON) document whose keys mirror :class:`JobConfig`. Unknown keys are
errors, so a typo never silently falls back to a default. :func:`load_job` turns every
problem into one :class:`ConfigError` whose lines name the field and what is allowed.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)
from pydantic_core import InitErrorDetails, PydanticCustomError

from inkjet.errors import describe
from inkjet.model.droplet import PICOLITRE_MM3
from inkjet.model.grid import AxisValue, axis_value, per_axis
from inkjet.model.levels import Levels, as_array, check_levels
from inkjet.model.library import DropletLibraryConfig
from inkjet.model.path import PATHS
from inkjet.model.tiling import Tiling, count_refusal

ControllerKind = Literal["ol", "cmpc", "dmpc", "custom"]
DualStep = Literal["bb", "nonmonotone-bb", "nesterov", "scaled-bb"]
"""How DMPC moves its prices (lines 9–10 of Algorithm 1; :mod:`inkjet.mpc.price_step`)."""
LocalSolver = Literal["closed_form", "piqp"]
"""How DMPC's shares take line 6 of Algorithm 1 (:class:`inkjet.mpc.share.Share`)."""
SweepPrecision = Literal["float64", "float32"]
"""The element type DMPC's sweeps hold their lanes in (:class:`inkjet.model.sweep.Sweep`)."""
CMPCSolver = Literal["piqp", "clarabel"]
"""CMPC's QP solver (:mod:`inkjet.mpc.cmpc`)."""
CLASS_SPEC = re.compile(r"[A-Za-z_]\w*(\.[A-Za-z_]\w*)*:[A-Za-z_]\w*")
"""``module:Class``, the module by its dotted import name."""
BUILTIN_SHAPES = ("t-shape", "square")


class ConfigError(ValueError):
    """A job configuration that cannot be used; the message lists every problem, one per line."""


def field_error(field: str, message: str) -> ValidationError:
    """An error located at ``field``, from a validator of the section holding it."""
    detail = InitErrorDetails(
        type=PydanticCustomError("value_error", message), loc=(field,), input=None
    )
    return ValidationError.from_exception_data("field", [detail])


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid")


MAX_PITCH_MM = 10.0


class GridConfig(_Section):
    """The ``nx × ny`` node grid and its pitch, one for both axes or one per axis."""

    nx: int = Field(60, ge=2, description="nodes along x")
    ny: int = Field(60, ge=2, description="nodes along y")
    pitch_mm: float | tuple[float, float] = Field(
        0.125, description="node spacing (mm): one number for both axes, or [x, y]"
    )

    @field_validator("pitch_mm", mode="before")
    @classmethod
    def _pitch(cls, value: Any) -> float | tuple[float, float]:
        return axis_value(value, "pitch", 0.0, MAX_PITCH_MM, "mm")

    @property
    def pitch_xy(self) -> tuple[float, float]:
        """(pitch along x, pitch along y) in mm."""
        return per_axis(self.pitch_mm)


class ModelConfig(_Section):
    """The controller's height model (paper §III)."""

    flowability: float | tuple[float, float] = Field(
        0.1,
        description="K on every link of a square grid, stable for K ≤ 0.25, or a pair [x, y], "
        "one K for the links along each axis; with a pitch per axis a link gets "
        "K · (pitch across it) / (pitch along it), docs/model.md",
    )
    volume_gain: float | None = Field(
        None,
        gt=0,
        le=10,
        description="the volume the model's droplet puts down per pL commanded; default: the "
        "droplet library's mean volume factor (`inkjet calibrate` fits it)",
    )
    droplet_width: float | tuple[float, float] | None = Field(
        None,
        description="σ of the model's droplet, a Gaussian spot, in mean pitches: one, or a "
        "pair [x, y]; default: the droplet library's mean droplet (`inkjet calibrate` fits it)",
    )
    adapt: bool = Field(
        False,
        description="after every layer, refit flowability and volume_gain to the scans so far "
        "(recursive least squares), so a job started on a wrong model converges to the "
        "printer's, docs/model.md",
    )
    flow_radius: int = Field(
        1, ge=0, le=10, description="links within this many nodes of the nozzle flow at a time step"
    )
    path: str = Field("raster", description=f"printing path, one of {sorted(PATHS)}")
    lift_tolerance: float = Field(
        1e-5, ge=0, lt=1, description="relative truncation of the lifted 𝒜, ℬ columns"
    )

    @field_validator("flowability", mode="before")
    @classmethod
    def _flowability(cls, value: Any) -> float | tuple[float, float]:
        return axis_value(value, "flowability", 0.0, 1.0)

    @field_validator("droplet_width", mode="before")
    @classmethod
    def _width(cls, value: Any) -> float | tuple[float, float] | None:
        return None if value is None else axis_value(value, "droplet_width", 0.0, 5.0)

    @model_validator(mode="after")
    def _path_known(self) -> ModelConfig:
        if self.path not in PATHS:
            raise ValueError(f"path must be one of {sorted(PATHS)}, got {self.path!r}")
        return self


class PartConfig(_Section):
    """What to print: a footprint shape, how many layers and how thick each is."""

    shape: str = Field(
        "t-shape",
        description="'t-shape', 'square', the path of a PNG mask with one pixel per node "
        "(dark = print), of a folder of such masks numbered by layer from 0, or of an STL "
        "solid (centred on the bed, sliced through the middle of every layer)",
    )
    layers: int = Field(5, ge=1, le=10_000)
    layer_height_mm: float = Field(0.03, gt=0, le=10)


MAX_TOLERANCE = 2e-4
"""The loosest Λ that keeps DMPC within 1e-5 of CMPC's cost: at Λ = 1e-4 the relative gap
was at most 2.3e-6 over the T-shape and the cone, N = 1, 3, 5, every dual step, and it grows
as Λ² (1e-3: up to 1.7e-4), so 2e-4 stays below 1e-5 (``benchmarks/bench_dual.py
--gap-tolerances``, docs/benchmarks.md)."""


class ControllerConfig(_Section):
    """Which controller picks the droplet volumes, and its MPC settings (paper §IV)."""

    model_config = ConfigDict(extra="forbid", serialize_by_alias=True)

    kind: ControllerKind = "dmpc"
    controller_class: str | None = Field(
        None,
        alias="class",
        description="with kind custom: the controller, as 'module:Class' of an importable "
        "module (docs/controllers.md)",
    )
    horizon: int = Field(5, ge=1, le=50, description="prediction horizon N (layers)")
    q: float = Field(1.0, gt=0, description="tracking weight Q")
    p: float = Field(1.0, gt=0, description="terminal weight P")
    r: float = Field(0.1, gt=0, description="input weight R (> 0 keeps the dual smooth)")
    v_min_pl: float = Field(0.0, ge=0, description="smallest droplet volume (pL)")
    v_max_pl: float = Field(937.5, gt=0, description="largest droplet volume (pL)")
    nominal_volume_pl: float | None = Field(
        None, gt=0, description="open-loop droplet volume; default: one layer height per cell"
    )
    regions: tuple[int, int] = Field((3, 3), description="DMPC partition px × py")
    tiles: tuple[int, int] | None = Field(
        None,
        description="DMPC on a cluster: the regions grouped into tx × ty tiles of whole "
        "regions, one per worker; default: the tiling whose largest tile with its halo is "
        "smallest for the live workers",
    )
    tolerance: float = Field(
        1e-4,
        gt=0,
        le=MAX_TOLERANCE,
        description="DMPC stop: relative price change Λ, at most 2e-4 (a looser stop leaves "
        "the solve more than 1e-5 of its optimal cost, docs/controllers.md)",
    )
    max_iterations: int = Field(500, ge=1, le=100_000, description="DMPC s_max")
    max_seconds: float | None = Field(
        None,
        gt=0,
        description="DMPC layer deadline (s): past it the solve stops with the last local "
        "minima, marked not converged; a printer does not wait for the controller",
    )
    local_solver: LocalSolver = "closed_form"
    dual_step: DualStep = Field(
        "scaled-bb",
        description="DMPC's price step: `scaled-bb`, Barzilai–Borwein in each node's lane "
        "metric with a non-monotone safeguard (the fewest iterations); `bb`, the paper's eq. "
        "(19); `nonmonotone-bb`, eq. (19) with the safeguard; `nesterov`, the fast gradient "
        "with adaptive restart (docs/benchmarks.md)",
    )
    sweep_precision: SweepPrecision = Field(
        "float64",
        description="DMPC's sweeps of the layer model: `float64`; or `float32`, the swept "
        "lanes in single precision, twice the lanes per vector instruction, DMPC still within "
        "1e-5 of CMPC's optimum but a cluster's heights within about 2e-8 mm of one "
        "process's instead of 1e-9 (docs/model.md, 'float32 sweeps')",
    )
    cmpc_solver: CMPCSolver | None = Field(
        None,
        description="CMPC's QP solver; default: piqp for N = 1, Clarabel for N > 1 (the "
        "faster one here, docs/reproduction.md)",
    )

    @field_validator("controller_class")
    @classmethod
    def _class_only_for_custom(cls, spec: str | None, info: ValidationInfo) -> str | None:
        kind = info.data.get("kind", "custom")  # absent when kind itself is invalid
        if spec is not None and kind != "custom":
            raise ValueError(f"only for kind 'custom', not {kind!r}; leave it out or unset")
        if spec is not None and not CLASS_SPEC.fullmatch(spec):
            raise ValueError(f"{spec!r} is not 'module:Class' (e.g. 'mymodule:MyController')")
        return spec

    @model_validator(mode="after")
    def _consistent(self) -> ControllerConfig:
        if self.kind == "custom" and self.controller_class is None:
            needs = "kind 'custom' needs the controller's class, as 'module:Class'"
            raise field_error("class", needs)
        if self.v_min_pl > self.v_max_pl:
            raise ValueError(
                f"v_min_pl ({self.v_min_pl}) must not exceed v_max_pl ({self.v_max_pl})"
            )
        if min(self.regions) < 1:
            raise ValueError(f"regions must be at least 1 × 1, got {self.regions}")
        return self


class PrinterConfig(BaseModel):
    """How the plant differs from the controller's model beyond the droplet library."""

    model_config = ConfigDict(extra="forbid")

    flowability_factor: float | tuple[float, float] = Field(
        1.2,
        description="the printer's K over the model's: one factor, or a pair [x, y] for the "
        "links along each axis",
    )
    drop_levels_pl: Levels | None = Field(
        None,
        description="the volumes a node can receive per layer, a list from 0 pL up, or "
        "{volume_pl, max_drops}; default: any volume",
    )

    @field_validator("flowability_factor", mode="before")
    @classmethod
    def _factor(cls, v: Any) -> float | tuple[float, float]:
        return axis_value(v, "flowability_factor", 0.0, 10.0)

    @field_validator("drop_levels_pl")
    @classmethod
    def _levels(cls, v: Levels | None) -> Levels | None:
        return check_levels(v) if isinstance(v, list) else v


class ScannerConfig(BaseModel):
    """The scanner's sampling, noise, resolution and dropouts."""

    model_config = ConfigDict(extra="forbid")

    points_per_profile: int = 800
    profile_width_mm: float = 10.0
    profile_spacing_mm: float | None = None
    noise_sigma_um: float = 1.0
    quantisation_um: float = 0.2
    dropout_probability: float = 0.01

    @field_validator("points_per_profile")
    @classmethod
    def _points(cls, v: int) -> int:
        if not 1 <= v <= 100_000:
            raise ValueError(f"points_per_profile must be between 1 and 100000, got {v}")
        return v

    @field_validator("profile_width_mm", "profile_spacing_mm")
    @classmethod
    def _positive(cls, v: float | None, info: ValidationInfo) -> float | None:
        if v is not None and not v > 0:
            raise ValueError(f"{info.field_name} must be > 0 mm, got {v}")
        return v

    @field_validator("noise_sigma_um", "quantisation_um")
    @classmethod
    def _non_negative(cls, v: float, info: ValidationInfo) -> float:
        if not v >= 0:
            raise ValueError(f"{info.field_name} must be ≥ 0 µm (0 switches it off), got {v}")
        return v

    @field_validator("dropout_probability")
    @classmethod
    def _dropout(cls, v: float) -> float:
        if not 0.0 <= v < 1.0:
            raise ValueError(f"dropout_probability must be ≥ 0 and < 1, got {v}")
        return v


class BridgeConfig(_Section):
    """Where a real printer and scanner meet the job: an outbox and an inbox (docs/printers.md)."""

    dir: Path | None = Field(
        None,
        description="the folder shared with the printer: layers go to <dir>/outbox/, scans "
        "come back in <dir>/inbox/; on a cluster an absolute path, as the plant-sim sees it",
    )
    timeout_s: float = Field(
        600.0,
        gt=0,
        description="seconds after sending a layer past which the job's status says no scan "
        "came; the job goes on waiting",
    )
    max_dropout: float = Field(
        0.05,
        ge=0,
        lt=1,
        description="largest share of a scan's points that may be missing (NaN or empty); "
        "below it they are filled from their neighbours, above it the scan is refused",
    )


class PlantConfig(_Section):
    """The plant: the printer and scanner emulation (sim), or a real printer (bridge)."""

    kind: Literal["sim", "bridge"] = Field(
        "sim",
        description="sim: the emulated printer and scanner below; bridge: a real printer "
        "through the files of plant.bridge",
    )
    library: DropletLibraryConfig = DropletLibraryConfig()
    printer: PrinterConfig = PrinterConfig()
    scanner: ScannerConfig = ScannerConfig()
    bridge: BridgeConfig = BridgeConfig()

    @model_validator(mode="after")
    def _bridge_complete(self) -> PlantConfig:
        if self.kind != "bridge":
            return self
        if self.bridge.dir is None:
            raise field_error(
                "bridge.dir", "kind 'bridge' needs the folder shared with the printer"
            )
        if self.printer.drop_levels_pl is None:
            raise field_error(
                "printer.drop_levels_pl",
                "kind 'bridge' needs the head's drop levels; a real printer "
                "jets whole drops, and its layers are level bitmaps",
            )
        return self


class JobConfig(_Section):
    """One print job: grid, model, part, controller and plant, and the seed of every draw."""

    name: str = Field("t-shape", min_length=1, max_length=100, pattern=r"^[A-Za-z0-9_.-]+$")
    seed: int = Field(0, ge=0, lt=2**63)
    compare_open_loop: bool = Field(
        True, description="also print open loop on the same printer draws, for comparison"
    )
    grid: GridConfig = GridConfig()
    model: ModelConfig = ModelConfig()
    part: PartConfig = PartConfig()
    controller: ControllerConfig = ControllerConfig()
    plant: PlantConfig = PlantConfig()

    @model_validator(mode="after")
    def _fits(self) -> JobConfig:
        nx, ny = self.grid.nx, self.grid.ny
        px, py = self.controller.regions
        if px * py > nx * ny:
            raise ValueError(
                f"controller.regions {px} × {py} asks for more regions than the "
                f"{nx * ny} nodes of the grid"
            )
        if px > nx or py > ny:
            raise ValueError(
                f"controller.regions {px} × {py} does not fit the {nx} × {ny} grid: "
                f"at most {nx} across and {ny} down"
            )
        if self.controller.tiles is not None:
            refusal = count_refusal(Tiling(*self.controller.tiles), px, py)
            if refusal:
                raise ValueError(refusal)
        refusal = stability_refusal(self.grid, self.model.flowability, "model.flowability")
        if refusal:
            raise ValueError(refusal)
        plant_k = scaled(self.model.flowability, self.plant.printer.flowability_factor)
        refusal = stability_refusal(self.grid, plant_k, "the printer's K (model × factor)")
        if refusal:
            raise ValueError(f"plant.printer.flowability_factor: {refusal}")
        if self.part.shape not in BUILTIN_SHAPES:
            from inkjet.model.grid import Grid
            from inkjet.model.parts import load_part  # reads the files: a bad part fails here

            grid = Grid(nx, ny, *self.grid.pitch_xy)
            load_part(self.part.shape, grid, self.part.layers, self.part.layer_height_mm)
        levels = self.plant.printer.drop_levels_pl
        if levels is not None:
            top = float(as_array(levels)[-1])
            if top > self.controller.v_max_pl:
                raise ValueError(
                    f"plant.printer.drop_levels_pl reaches {top:g} pL, above "
                    f"controller.v_max_pl ({self.controller.v_max_pl:g} pL), the most a node "
                    "may be given"
                )
        source = self.plant.library.source
        if source != "synthetic" and not Path(source).is_file():
            raise ValueError(f"plant.library.source: no droplet library file at {source}")
        return self

    @property
    def controllers(self) -> tuple[ControllerKind, ...]:
        """The controllers a print of the job runs, in order: open loop first if compared."""
        kind = self.controller.kind
        return ("ol", kind) if self.compare_open_loop and kind != "ol" else (kind,)

    @property
    def nominal_volume_pl(self) -> float:
        """Open-loop droplet volume: the configured one, or one layer height over a cell."""
        if self.controller.nominal_volume_pl is not None:
            return self.controller.nominal_volume_pl
        pitch_x, pitch_y = self.grid.pitch_xy
        return self.part.layer_height_mm * (pitch_x * pitch_y) / PICOLITRE_MM3


def scaled(value: AxisValue, factor: AxisValue) -> AxisValue:
    """``value × factor``, axis by axis where either is a pair."""
    if isinstance(value, tuple) or isinstance(factor, tuple):
        (vx, vy), (fx, fy) = per_axis(value), per_axis(factor)
        return (vx * fx, vy * fy)
    return value * factor


def stability_refusal(grid: GridConfig, flowability: AxisValue, what: str) -> str:
    """Why ``flowability`` makes the step model unstable on the job's grid; "" if it does not
    (see :func:`inkjet.model.flow.max_stable_flowability`)."""
    from inkjet.model.flow import busiest_degree, max_stable_flowability
    from inkjet.model.grid import Grid

    shape = Grid(grid.nx, grid.ny, *grid.pitch_xy)
    if busiest_degree(shape, flowability) <= 1.0 + 1e-12:
        return ""
    limit = max_stable_flowability(shape)
    pitch_x, pitch_y = grid.pitch_xy
    pitch = "" if pitch_x == pitch_y else f" of the {pitch_x:g} × {pitch_y:g} mm grid"
    if not isinstance(flowability, tuple):
        return f"{what} {flowability:g} is outside the stable range 0 < K ≤ {limit:g}{pitch}"
    degree = busiest_degree(shape, flowability)
    return (
        f"{what} [{flowability[0]:g}, {flowability[1]:g}] is outside the stable range{pitch}: "
        f"a node's links would carry {degree:.3g} in total, at most 1 (K ≤ {limit:g} for one "
        "K on both axes)"
    )


def parse_job(data: Any) -> JobConfig:
    """Validate a decoded job document, raising :class:`ConfigError` with readable lines."""
    if data is None:
        raise ConfigError(
            "job: empty; a job names at least what differs from the defaults "
            "(`inkjet example-job` prints them all, `{}` takes them as they are)"
        )
    if not isinstance(data, dict):
        raise ConfigError(f"job: expected a mapping of settings, got {type(data).__name__}")
    try:
        return JobConfig.model_validate(data)
    except ValidationError as err:
        raise ConfigError(describe(err)) from None


def load_job(path: str | Path) -> JobConfig:
    """Read and validate a job file (YAML or JSON)."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as err:
        raise ConfigError(f"job file {path}: cannot read it ({err.strerror})") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as err:
        raise ConfigError(f"job file {path}: not valid YAML ({err})") from None
    if data is None:
        raise ConfigError(
            f"job file {path} is empty; write the settings that differ from the defaults "
            "(`inkjet example-job` prints them all; a file holding `{}` takes them as they are)"
        )
    return parse_job(data)


def dump_job(job: JobConfig) -> str:
    """The job as YAML, every setting spelled out (for results and as a template)."""
    return yaml.safe_dump(job.model_dump(mode="json"), sort_keys=False)
