"""Closed-loop printing in one process: plan a layer, print it, scan it, repeat.

Every controller of a job prints on its own copy of the same plant (same seed), so open
loop and MPC meet exactly the same droplets, placement errors and scanner noise.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from datetime import UTC, datetime
from typing import Any

import numpy as np

from inkjet.calibration.check import LayerFit, checked_fit
from inkjet.calibration.fit import Adaptation, LayerEvidence, refitted
from inkjet.config import ControllerKind, JobConfig
from inkjet.job import build_library
from inkjet.mpc.job_model import ControlModel, build_control_model
from inkjet.plant.bridge import BridgePlant, make_plant
from inkjet.plant.emulated import Plant
from inkjet.printing.controllers import LayerPlan, make_controller, remodelled


@dataclass(frozen=True)
class LayerRecord:
    """One printed layer: the pattern sent, the true heights after it, and the scan."""

    layer: int
    pattern: np.ndarray
    heights: np.ndarray
    scan: np.ndarray
    seconds: float
    iterations: int
    converged: bool
    fit: LayerFit | None = None  # the model's prediction of the layer against its scan
    adapted: dict[str, object] | None = None  # with model.adapt: the model planned the next on

    def without_maps(self) -> LayerRecord:
        """The record without its maps, for a layer whose maps are on disk already.

        A run's metrics and plot read the maps of its last layer only; keeping the earlier
        ones' would grow with layers × nodes.
        """
        empty = np.empty(0)
        return replace(self, pattern=empty, heights=empty, scan=empty)


@dataclass
class PrintRun:
    """A whole part printed by one controller."""

    controller: str
    reference: np.ndarray  # final desired heights by node
    layers: list[LayerRecord]

    def tracking_error(self) -> float:
        """‖e‖₂ (mm): 2-norm over the whole grid of final heights minus the reference."""
        return float(np.linalg.norm(self.layers[-1].heights - self.reference))

    def metrics(self) -> dict[str, Any]:
        error = self.layers[-1].heights - self.reference
        seconds = [r.seconds for r in self.layers]
        return {
            "controller": self.controller,
            "tracking_error_l2_mm": self.tracking_error(),
            "rms_error_mm": float(np.sqrt(np.mean(error**2))),
            "max_abs_error_mm": float(np.abs(error).max()),
            "median_layer_seconds": float(np.median(seconds)),
            "mean_layer_seconds": float(np.mean(seconds)),
            "layers": [
                {
                    "layer": r.layer,
                    "seconds": r.seconds,
                    "iterations": r.iterations,
                    "converged": r.converged,
                    **({"model_error": asdict(r.fit)} if r.fit else {}),
                    **({"adapted_model": r.adapted} if r.adapted else {}),
                }
                for r in self.layers
            ],
        }


LayerCallback = Callable[[str, LayerRecord], None]


def scanned(
    model: ControlModel,
    adaptation: Adaptation | None,
    layer: int,
    plan: LayerPlan,
    before: np.ndarray,
    heights: np.ndarray,
    measured: np.ndarray,
) -> tuple[LayerRecord, ControlModel]:
    """What a printed layer's scan leaves, in one process and on a cluster alike: its record
    (with the model's fit to the scan) and the model the next layer plans on — refitted to
    the scan by ``adaptation``, if the print adapts, else ``model``.

    ``before`` is the scan layer ``layer`` was planned on, ``heights`` the plant's heights
    after it as the plant reports them, ``measured`` the new scan.
    """
    fit = checked_fit(model, before, plan.pattern, measured, layer)
    adapted = None
    if adaptation is not None:
        evidence = LayerEvidence(before, model.jetted(plan.pattern), measured)
        model = refitted(model, adaptation.update(evidence))
        adapted = adaptation.parameters.as_settings()
    record = LayerRecord(
        layer, plan.pattern, heights, measured, plan.seconds, plan.iterations,
        plan.converged, fit, adapted,
    )  # fmt: skip
    return record, model


def print_part(
    model: ControlModel,
    plant: Plant | BridgePlant,
    kind: ControllerKind,
    on_layer: LayerCallback | None = None,
) -> PrintRun:
    """Print all layers of the job with controller ``kind`` on ``plant``.

    With ``model.adapt`` (and a controller that plans on the model) every scan refits the
    model (:class:`inkjet.calibration.fit.Adaptation`) and the next layer is planned on it.
    """
    controller = make_controller(kind, model)
    adaptation = Adaptation.of_model(model) if model.job.model.adapt and kind != "ol" else None
    measured = plant.heights.copy()  # the substrate is flat and known before the first layer
    records = []
    for layer in range(model.job.part.layers):
        plan = controller.plan(measured, layer)
        before, measured = measured, plant.print_layer(plan.pattern, layer)
        heights = plant.heights.copy()
        record, model = scanned(model, adaptation, layer, plan, before, heights, measured)
        if adaptation is not None:
            controller = remodelled(controller, kind, model)
        records.append(record)
        if on_layer:
            on_layer(kind, record)
    return PrintRun(kind, model.reference(model.job.part.layers), records)


def run_job(
    job: JobConfig, on_layer: LayerCallback | None = None, run: str | None = None
) -> dict[str, PrintRun]:
    """Print the job with its controller and, if asked, open loop on the same plant draws.

    ``run`` names this print's files at a printer bridge (``<run>_<controller>_layer_NNN…``);
    default: the job's name and the time now, so a print never takes an older one's scans.
    """
    run = run or f"{job.name}-{datetime.now(UTC):%Y%m%dT%H%M%S}"
    library = build_library(job)
    model = build_control_model(job, library)
    return {
        kind: print_part(model, make_plant(job, f"{run}_{kind}", library), kind, on_layer)
        for kind in job.controllers
    }
