"""The model fitted to a printer: its parameters from the layers sent and the scans received.

The model predicts a printed layer from the heights before it and the volumes the head
jetted (one layer of eq. 6):

    ĥ(θ) = 𝒜(K) h + ℬ(K, g, σ) u'

with θ its free parameters: the flowability K (one per axis where the pitches differ, see
:func:`inkjet.model.flow.link_flowability`), the volume gain g (volume landed per pL jetted) and
the width σ of its droplet, a round Gaussian spot in mean pitches. Each scanned layer gives
one equation per node, scan = ĥ(θ) + e, so θ is the least-squares fit over every node of
every layer (:func:`fit`), and its standard errors say how well the scans pin each
parameter down (docs/model.md, "Fitting the model to a printer"):

* g is fixed by the mass the scans gain, so any layer identifies it;
* K smooths all the material under the nozzle and σ spreads only the new droplets, so they
  are told apart by a surface with slopes under new droplets — edges, or volumes that vary
  from node to node — and a uniform layer on a flat bed identifies neither.

While printing (``model.adapt``), :class:`Adaptation` folds each new layer into the fit
recursively (recursive least squares with a forgetting factor), keeping only θ and its
covariance, so its cost per layer does not grow with the layers printed.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any

import numpy as np

from inkjet.model.droplet import PICOLITRE_MM3, spot_stencil
from inkjet.model.flow import busiest_degree, link_flowability
from inkjet.model.grid import AxisValue, Grid, nodes_per_mean_pitch, per_axis
from inkjet.model.sweep import Droplets, Sweep
from inkjet.model.tiles import Tile

if TYPE_CHECKING:
    from inkjet.config import JobConfig
    from inkjet.mpc.job_model import ControlModel

IDENTIFIED = 0.1
"""Largest standard error, relative to its value, of a parameter the scans identify."""

FLOW_FLOOR = 0.01
"""The share of its stable limit below which a flowability counts as about zero: a fit of
0.0003 ± 0.0001 identifies a printer whose material does not flow, not a value to 30 %."""

WIDTH_RANGE = (0.05, 3.0)
GAIN_RANGE = (0.05, 10.0)


@dataclass(frozen=True)
class Parameters:
    """The model's fitted parameters: K, volume gain, droplet width (mean pitches); K and the
    width per axis (pairs) where the grid's pitches differ."""

    flowability: AxisValue
    volume_gain: float
    droplet_width: AxisValue

    @property
    def per_axis(self) -> bool:
        return isinstance(self.flowability, tuple)

    def names(self) -> list[str]:
        if not self.per_axis:
            return ["flowability", "volume gain", "droplet width"]
        return ["flowability along x", "flowability along y", "volume gain",
                "droplet width along x", "droplet width along y"]  # fmt: skip

    def vector(self) -> np.ndarray:
        return np.array([*_values(self.flowability), self.volume_gain,
                         *_values(self.droplet_width)])  # fmt: skip

    @classmethod
    def of_vector(cls, theta: np.ndarray, per_axis: bool) -> Parameters:
        v = [float(x) for x in theta]
        if per_axis:
            return cls((v[0], v[1]), v[2], (v[3], v[4]))
        return cls(v[0], v[1], v[2])

    @classmethod
    def of_model(cls, model: ControlModel) -> Parameters:
        """The parameters a job's model runs on, per axis where the grid's pitches differ."""
        k, width = model.job.model.flowability, model.job.model.droplet_width
        if width is None:
            width = stencil_width(model.stencil, model.grid)
        paired = isinstance(k, tuple) or isinstance(width, tuple)  # given per axis
        if paired or model.grid.pitch_x != model.grid.pitch_y:
            return cls(per_axis(k), model.volume_factor, per_axis(width))
        return cls(k, model.volume_factor, width)

    @classmethod
    def of_settings(cls, settings: dict[str, Any]) -> Parameters:
        """The parameters of :meth:`as_settings`' dictionary (a stored layer's)."""

        def axis(value: float | list[float]) -> AxisValue:
            return (float(value[0]), float(value[1])) if isinstance(value, list) else float(value)

        return cls(axis(settings["flowability"]), float(settings["volume_gain"]),
                   axis(settings["droplet_width"]))  # fmt: skip

    def as_settings(self) -> dict[str, object]:
        """The job's ``model`` settings that hold these parameters."""

        def axis(value: AxisValue) -> object:
            return list(value) if isinstance(value, tuple) else value

        return {
            "flowability": axis(self.flowability),
            "volume_gain": self.volume_gain,
            "droplet_width": axis(self.droplet_width),
        }


def _values(value: AxisValue) -> tuple[float, ...]:
    return value if isinstance(value, tuple) else (value,)


def with_parameters(job: JobConfig, parameters: Parameters) -> JobConfig:
    """``job`` with ``parameters`` in its ``model`` settings, not validated again.

    An emulated printer is defined relative to the model (K × ``flowability_factor``), so
    its factor is rescaled to keep the printer's own K: a fit changes the model, never the
    printer it was fitted to.
    """
    from inkjet.config import scaled

    model = job.model.model_copy(
        update={
            "flowability": parameters.flowability,
            "volume_gain": parameters.volume_gain,
            "droplet_width": parameters.droplet_width,
        }
    )
    printer_k = scaled(job.model.flowability, job.plant.printer.flowability_factor)
    factor = scaled(printer_k, _reciprocal(parameters.flowability))
    printer = job.plant.printer.model_copy(update={"flowability_factor": factor})
    plant = job.plant.model_copy(update={"printer": printer})
    return job.model_copy(update={"model": model, "plant": plant})


def _reciprocal(value: AxisValue) -> AxisValue:
    return (1 / value[0], 1 / value[1]) if isinstance(value, tuple) else 1 / value


def refitted(model: ControlModel, parameters: Parameters) -> ControlModel:
    """``model`` with ``parameters`` (:func:`with_parameters`), the rest as it is."""
    from inkjet.job import model_stencil

    job = with_parameters(model.job, parameters)
    stencil = model_stencil(job, library=None)
    return replace(model, job=job, stencil=stencil, volume_factor=parameters.volume_gain)


def stencil_width(stencil: np.ndarray, grid: Grid) -> AxisValue:
    """The Gaussian σ (mean pitches) with the second moment of ``stencil``, a starting guess:
    one for both axes on a square grid, (along x, along y) on another.

    A Gaussian integrated over cells has variance σ² + 1/12 node² along each axis.
    """
    size = stencil.shape[0]
    offsets = np.arange(size) - size // 2
    across, down = nodes_per_mean_pitch(grid.pitch_mm)
    widths = []
    for marginal, nodes_per_pitch in ((stencil.sum(axis=0), across), (stencil.sum(axis=1), down)):
        mean = marginal @ offsets
        variance = marginal @ (offsets - mean) ** 2 - 1.0 / 12.0
        widths.append(float(np.sqrt(max(variance, WIDTH_RANGE[0] ** 2)) / nodes_per_pitch))
    if grid.pitch_x != grid.pitch_y:
        return (widths[0], widths[1])
    return float(np.sqrt(np.mean(np.square(widths))))


@dataclass(frozen=True)
class LayerEvidence:
    """One printed layer: the heights it was printed on, what was jetted, and its scan."""

    before: np.ndarray  # mm by node: the scan before (the flat bed before the first layer)
    jetted: np.ndarray  # pL by node: what the head jetted (on its drop levels, if any)
    scan: np.ndarray  # mm by node


@dataclass(frozen=True)
class LayerPredictor:
    """ĥ(θ) on a job's grid and path, for any parameters θ: one forward sweep per θ, the
    layers as lanes of it."""

    grid: Grid
    path: np.ndarray
    flow_radius: int
    stencil_radius: int

    @classmethod
    def of_model(cls, model: ControlModel) -> LayerPredictor:
        return cls(model.grid, model.path, model.job.model.flow_radius, model.stencil.shape[0] // 2)

    def sweep(self, parameters: Parameters) -> Sweep:
        stencil = spot_stencil(parameters.droplet_width, self.grid.pitch_mm, self.stencil_radius)
        droplets = Droplets.uniform(stencil, self.path, parameters.volume_gain)
        k = link_flowability(self.grid, parameters.flowability)
        scale = PICOLITRE_MM3 / self.grid.cell_area
        return Sweep(Tile.whole(self.grid), self.path, k, self.flow_radius, droplets, scale)

    def predict(self, parameters: Parameters, layers: list[LayerEvidence]) -> np.ndarray:
        """The predicted layers, (nodes, layers) in mm."""
        before = np.stack([layer.before for layer in layers], axis=1)
        jetted = np.stack([layer.jetted for layer in layers], axis=1)
        return self.sweep(parameters).forward(before, jetted)[:, : len(layers)]

    def bounds(self, per_axis: bool) -> tuple[np.ndarray, np.ndarray]:
        """A box of parameters whose step model is stable (:func:`busiest_degree` ≤ 1):
        one K up to the stable limit, or each axis's K carrying at most half of it."""
        ratio = self.grid.pitch_y / self.grid.pitch_x
        if per_axis:
            flow_low, flow_high = [1e-6, 1e-6], [0.25 / ratio, 0.25 * ratio]
        else:
            flow_low, flow_high = [1e-6], [0.999 / busiest_degree(self.grid, 1.0)]
        axes = 2 if per_axis else 1
        low = [*flow_low, GAIN_RANGE[0], *[WIDTH_RANGE[0]] * axes]
        high = [*flow_high, GAIN_RANGE[1], *[WIDTH_RANGE[1]] * axes]
        return np.array(low), np.array(high)


@dataclass(frozen=True)
class Fit:
    """Fitted parameters, their standard errors, and how well they and a start predict."""

    parameters: Parameters
    standard_errors: np.ndarray  # one per :meth:`Parameters.names`, absolute
    correlations: np.ndarray  # (p, p)
    rms_um: list[float]  # per layer, scan against the fitted prediction
    start_rms_um: list[float]  # per layer, scan against the starting parameters' prediction
    predicted: np.ndarray  # (nodes, layers) mm, the fitted prediction
    floors: np.ndarray  # per parameter: values below it count as that small (see unidentified)

    def relative_errors(self) -> np.ndarray:
        """Standard errors over the values — over the floor where a value is below it (a
        flowability of ~0 is identified as that, if its error is small beside the floor)."""
        return self.standard_errors / np.maximum(np.abs(self.parameters.vector()), self.floors)

    def unidentified(self) -> list[str]:
        """Why each parameter the scans do not pin down is not: one line each; [] if none."""
        names = self.parameters.names()
        lines = []
        for i, relative in enumerate(self.relative_errors()):
            if relative <= IDENTIFIED:
                continue
            others = np.abs(self.correlations[i]).copy()
            others[i] = 0.0
            j = int(np.argmax(others))
            correlation = self.correlations[i, j]
            partner = (
                f"; it trades off against the {names[j]} (correlation {correlation:+.2f})"
                if others[j] > 0.9
                else ""
            )
            lines.append(
                f"{names[i]}: not identified by these scans — its standard error is "
                f"{min(relative, 99.99):.0%} of its value, above {IDENTIFIED:.0%}{partner}"
            )
        return lines


def fit(predictor: LayerPredictor, layers: list[LayerEvidence], start: Parameters) -> Fit:
    """The least-squares θ over every node of ``layers``, from ``start`` (scipy's TRF)."""
    from scipy.optimize import least_squares

    scans = np.stack([layer.scan for layer in layers], axis=1)
    per_axis = start.per_axis

    def residuals(theta: np.ndarray) -> np.ndarray:
        predicted = predictor.predict(Parameters.of_vector(theta, per_axis), layers)
        return ((predicted - scans) * 1e3).ravel()  # µm

    low, high = predictor.bounds(per_axis)
    x0 = np.clip(start.vector(), low * 1.01, high * 0.99)
    result = least_squares(residuals, x0, bounds=(low, high), x_scale=x0, diff_step=1e-4)
    parameters = Parameters.of_vector(result.x, per_axis)
    dof = max(result.fun.size - x0.size, 1)
    variance = float(result.fun @ result.fun) / dof
    jac = result.jac
    covariance = variance * np.linalg.pinv(jac.T @ jac)
    errors = np.sqrt(np.clip(np.diag(covariance), 0.0, None))
    scale = np.where(errors > 0, errors, 1.0)
    correlations = covariance / np.outer(scale, scale)
    predicted = predictor.predict(parameters, layers)
    axes = 2 if per_axis else 1
    floors = np.array([*(FLOW_FLOOR * high[:axes]), 0.0, *[WIDTH_RANGE[0]] * axes])
    start_predicted = predictor.predict(Parameters.of_vector(x0, per_axis), layers)
    return Fit(
        parameters,
        errors,
        correlations,
        _rms_um(scans - predicted),
        _rms_um(scans - start_predicted),
        predicted,
        floors,
    )


def _rms_um(errors: np.ndarray) -> list[float]:
    return [float(v) for v in np.sqrt(np.mean(errors**2, axis=0)) * 1e3]


@dataclass
class Adaptation:
    """θ refitted after every layer (``model.adapt``): recursive least squares.

    The state is θ and its covariance P. A new layer's scan is folded in by minimising
    ‖scan − ĥ(θ)‖² / s² + (θ − θ₀)ᵀ (P / λ)⁻¹ (θ − θ₀) — the old layers' evidence as a
    prior, discounted by the forgetting factor λ so a drifting printer is followed — by a
    few Gauss–Newton steps, each one sweep per parameter (finite differences); s² is the
    layer's own residual variance. P starts at 50 % of each starting value.
    """

    predictor: LayerPredictor
    parameters: Parameters
    forgetting: float = 0.7
    covariance: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        self.covariance = np.diag((0.5 * self.parameters.vector()) ** 2)

    @classmethod
    def of_model(cls, model: ControlModel) -> Adaptation:
        return cls(LayerPredictor.of_model(model), Parameters.of_model(model))

    def update(self, layer: LayerEvidence, steps: int = 3) -> Parameters:
        """Fold one printed layer in; the parameters the next layer is planned with."""
        per_axis = self.parameters.per_axis
        prior = self.parameters.vector()
        prior_information = np.linalg.inv(self.covariance / self.forgetting)
        low, high = self.predictor.bounds(per_axis)
        theta, information = prior.copy(), prior_information
        for _ in range(steps):
            predicted, jac = self._linearised(theta, layer, per_axis)
            residual = (layer.scan - predicted) * 1e3
            variance = max(float(residual @ residual) / residual.size, 1e-12)
            information = prior_information + jac.T @ jac / variance
            gradient = jac.T @ residual / variance - prior_information @ (theta - prior)
            theta = np.clip(theta + np.linalg.solve(information, gradient), low, high)
        self.covariance = np.linalg.inv(information)
        self.parameters = Parameters.of_vector(theta, per_axis)
        return self.parameters

    def _linearised(
        self, theta: np.ndarray, layer: LayerEvidence, per_axis: bool
    ) -> tuple[np.ndarray, np.ndarray]:
        """ĥ(θ) and its Jacobian (µm per unit of each parameter), by forward differences."""
        predicted = self._predict(theta, layer, per_axis)
        columns = []
        for i in range(theta.size):
            step = 1e-4 * max(abs(theta[i]), 1e-6)
            moved = theta.copy()
            moved[i] += step
            columns.append((self._predict(moved, layer, per_axis) - predicted) * 1e3 / step)
        return predicted, np.stack(columns, axis=1)

    def _predict(self, theta: np.ndarray, layer: LayerEvidence, per_axis: bool) -> np.ndarray:
        return self.predictor.predict(Parameters.of_vector(theta, per_axis), [layer])[:, 0]
