"""The result directory of a print job, the same whether printed in one process or a cluster.

Layout::

    job.yaml                      the validated job, every setting spelled out
    metrics.json                  per controller: ‖e‖₂, RMS, max error, per-layer time/iterations
    <controller>/layer_NNN.npz    heights (true), scan (measured), pattern (pL, the command),
                                  reference and, with drop levels, jetted (pL on the levels);
                                  each an (ny, nx) map; written as the layer completes
    <controller>/layer_NNN_levels.png, .json
                                  with drop levels: the printer-ready layer (inkjet.plant.bitmaps)
    final_profile.png             final heights against the reference, OL and MPC (Fig. 6)
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from inkjet.calibration.check import LayerFit
from inkjet.config import JobConfig, dump_job
from inkjet.files import atomic_write
from inkjet.model.grid import Grid
from inkjet.model.parts import load_part
from inkjet.plant.bitmaps import LevelBitmap
from inkjet.printing.closed_loop import LayerRecord, PrintRun


def layer_file(directory: Path, controller: str, layer: int) -> Path:
    return directory / controller / f"layer_{layer:03d}.npz"


def write_layer(
    directory: Path,
    controller: str,
    record: LayerRecord,
    reference: np.ndarray,
    grid: Grid,
    bitmap: LevelBitmap | None = None,
) -> Path:
    """Store one completed layer, and its printer-ready bitmap if the head has levels.

    With levels the map ``jetted`` (what the head jets, pL by node) goes beside ``pattern``
    (the controller's command); without, the head jets the command itself.
    """
    path = layer_file(directory, controller, record.layer)
    maps: dict[str, Any] = {
        "heights": record.heights,
        "scan": record.scan,
        "pattern": record.pattern,
        "reference": reference,
    }
    if bitmap is not None:
        maps["jetted"] = bitmap.jetted(record.pattern)
    fields: dict[str, Any] = {k: grid.to_map(v) for k, v in maps.items()}
    fields |= {"seconds": record.seconds, "iterations": record.iterations,
               "converged": record.converged, **fit_fields(record.fit)}  # fmt: skip
    if record.adapted:
        fields["adapted_model"] = json.dumps(record.adapted)
    atomic_write(
        path,
        lambda f: np.savez_compressed(f, **fields),
    )
    if bitmap is not None:
        bitmap.write(path.with_name(f"{path.stem}_levels.png"), record.pattern, record.layer)
    return path


def read_layer(directory: Path, controller: str, layer: int) -> LayerRecord:
    with np.load(layer_file(directory, controller, layer)) as data:
        return LayerRecord(
            layer,
            data["pattern"].ravel(),
            data["heights"].ravel(),
            data["scan"].ravel(),
            float(data["seconds"]),
            int(data["iterations"]),
            bool(data["converged"]),
            stored_fit(data),
            json.loads(str(data["adapted_model"])) if "adapted_model" in data else None,
        )


def fit_fields(fit: LayerFit | None) -> dict[str, float]:
    """A layer file's fields of the model's fit (:mod:`inkjet.calibration.check`), if known."""
    return {} if fit is None else {"model_error_um": fit.rms_um, "model_error_share": fit.share}


def stored_fit(data: Mapping[str, np.ndarray]) -> LayerFit | None:
    """The fit a layer file holds; None for one written before fits were stored."""
    if "model_error_um" not in data:
        return None
    return LayerFit(float(data["model_error_um"]), float(data["model_error_share"]))


def write_job(directory: Path, job: JobConfig) -> None:
    atomic_write(directory / "job.yaml", lambda f: f.write(dump_job(job).encode()))


def write_metrics(directory: Path, runs: dict[str, PrintRun]) -> dict[str, dict[str, Any]]:
    metrics = {kind: run.metrics() for kind, run in runs.items()}
    if "ol" in runs and len(runs) > 1:
        ol = runs["ol"].tracking_error()
        for kind, run in runs.items():
            if kind != "ol":
                metrics[kind]["improvement_over_ol"] = 1.0 - run.tracking_error() / ol
    atomic_write(
        directory / "metrics.json", lambda f: f.write(json.dumps(metrics, indent=2).encode())
    )
    return metrics


def write_results(
    directory: Path, job: JobConfig, runs: dict[str, PrintRun], grid: Grid
) -> dict[str, dict[str, Any]]:
    """Write everything: job, every layer of every controller, metrics and the profile plot."""
    from inkjet.printing.plots import final_profile_figure

    directory.mkdir(parents=True, exist_ok=True)
    write_job(directory, job)
    bitmap = LevelBitmap.of(job)
    height = job.part.layer_height_mm
    part = load_part(job.part.shape, grid, job.part.layers, height)
    for kind, run in runs.items():
        for record in run.layers:
            reference = height * part.covered(record.layer + 1)
            write_layer(directory, kind, record, reference, grid, bitmap)
    final_profile_figure(runs, grid, directory / "final_profile.png")
    return write_metrics(directory, runs)
