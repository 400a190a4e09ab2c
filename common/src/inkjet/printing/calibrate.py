"""``inkjet calibrate``: print a short calibration run, fit the model, write the fitted job.

The run prints the first layers of the job's part on the job's plant — the printer through
its bridge, or the emulator — each node given the open-loop volume varied by a seeded
factor in [1 − v, 1 + v] (``variation``), so that the scans hold slopes under new droplets
wherever the part is: what tells the flowability from the droplet's width
(:mod:`inkjet.calibration.fit`). Then the model is fitted to every scanned node, and a copy of
the job is written with the fitted ``model`` settings — unless a parameter is not
identified, when nothing is written and the reason is given.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import yaml

from inkjet.calibration.fit import (
    Fit,
    LayerEvidence,
    LayerPredictor,
    Parameters,
    fit,
    with_parameters,
)
from inkjet.config import ConfigError, JobConfig, dump_job, parse_job
from inkjet.job import build_library
from inkjet.mpc.job_model import ControlModel, build_control_model
from inkjet.plant.bridge import BridgePlant, make_plant
from inkjet.plant.emulated import Plant

CALIBRATION_STREAM = 0xCA1
"""Seed word of the calibration run's volume variation, apart from the plant's streams."""


class CalibrationError(ValueError):
    """The scans do not identify the model's parameters; the message says which and why."""


@dataclass(frozen=True)
class Calibration:
    """A calibration run's evidence and the fit to it."""

    job: JobConfig
    layers: list[LayerEvidence]
    fit: Fit

    def calibrated_job(self) -> JobConfig:
        """The job with the fitted model (:func:`inkjet.calibration.fit.with_parameters`),
        validated as a whole."""
        fitted = with_parameters(self.job, self.fit.parameters)
        try:
            return parse_job(fitted.model_dump(mode="json"))
        except ConfigError as err:
            raise CalibrationError(f"the fitted model makes an invalid job: {err}") from None


def calibration_pattern(model: ControlModel, layer: int, variation: float) -> np.ndarray:
    """Layer ``layer``'s open-loop volumes, each node's varied by a factor in [1 ± variation]."""
    rng = np.random.default_rng([model.job.seed, layer, CALIBRATION_STREAM])
    nominal = model.open_loop_pattern(layer)
    factors = 1.0 + variation * rng.uniform(-1.0, 1.0, nominal.size)
    c = model.job.controller
    return np.clip(nominal * factors, c.v_min_pl, c.v_max_pl)


def calibrate(
    job: JobConfig,
    layers: int = 3,
    variation: float = 0.9,
    plant: Plant | BridgePlant | None = None,
    on_layer: Callable[[int], None] | None = None,
) -> Calibration:
    """Print ``layers`` calibration layers on ``plant`` (default: the job's) and fit the model."""
    if not 1 <= layers <= job.part.layers:
        raise CalibrationError(
            f"layers: a calibration prints 1 to part.layers ({job.part.layers}) layers of "
            f"the part, got {layers}"
        )
    if not 0.0 <= variation < 1.0:
        raise CalibrationError(f"variation must be ≥ 0 and < 1, got {variation}")
    library = build_library(job)
    model = build_control_model(job, library)
    run = f"{job.name}-calibration-{datetime.now(UTC):%Y%m%dT%H%M%S}"
    plant = plant or make_plant(job, run, library)
    evidence, before = [], plant.heights.copy()
    for layer in range(layers):
        pattern = calibration_pattern(model, layer, variation)
        scan = plant.print_layer(pattern, layer)
        evidence.append(LayerEvidence(before, model.jetted(pattern), scan))
        before = scan
        if on_layer:
            on_layer(layer)
    printed = [float(np.sum(layer.jetted)) for layer in evidence]
    if min(printed) <= 0:
        raise CalibrationError(
            f"layer {printed.index(min(printed))} of the calibration jetted nothing: the part "
            "has no nodes there, so its scan says nothing of the droplets"
        )
    return Calibration(job, evidence, fit(LayerPredictor.of_model(model), evidence,
                                          Parameters.of_model(model)))  # fmt: skip


def report(calibration: Calibration) -> dict[str, object]:
    """What the fit found, for ``calibration.json`` and the command's lines."""
    fitted = calibration.fit
    names = fitted.parameters.names()
    return {
        "parameters": dict(zip(names, fitted.parameters.vector().tolist(), strict=True)),
        "standard_errors": dict(zip(names, fitted.standard_errors.tolist(), strict=True)),
        "settings": {"model": fitted.parameters.as_settings()},
        "layers": [
            {"layer": i, "rms_um_fitted": after, "rms_um_before": before}
            for i, (after, before) in enumerate(
                zip(fitted.rms_um, fitted.start_rms_um, strict=True)
            )
        ],
        "unidentified": fitted.unidentified(),
    }


def write(calibration: Calibration, out: Path, report_dir: Path) -> None:
    """The report always; the calibrated job only if every parameter is identified."""
    report_dir.mkdir(parents=True, exist_ok=True)
    (report_dir / "calibration.json").write_text(json.dumps(report(calibration), indent=2))
    from inkjet.printing.plots import calibration_figure

    fitted, grid = calibration.fit, build_control_model(calibration.job).grid
    scans = np.stack([layer.scan for layer in calibration.layers], axis=1)
    calibration_figure(scans, fitted.predicted, fitted.rms_um, grid, report_dir / "calibration.png")
    unidentified = calibration.fit.unidentified()
    if unidentified:
        raise CalibrationError(
            "the calibration does not identify the model, so no job was written:\n"
            + "\n".join(unidentified)
            + "\nprint more layers (--layers), a part with edges or more varied volumes "
            "(--variation), or scan with less noise"
        )
    job = calibration.calibrated_job()
    header = f"# {calibration.job.name}, calibrated {datetime.now(UTC):%Y-%m-%d %H:%M} UTC:\n"
    header += "".join(
        f"#   {line}\n" for line in yaml.safe_dump(report(calibration)["parameters"]).splitlines()
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(header + dump_job(job))
