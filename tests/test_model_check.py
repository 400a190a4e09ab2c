"""The model's one-step prediction against each layer's scan: exact where the printer is the
model, small on the emulator, and a warning where the printer's physics are far from it."""

from __future__ import annotations

import logging

import numpy as np
import pytest
from inkjet.calibration.check import MISMATCH, layer_fit
from inkjet.config import JobConfig
from inkjet.mpc.job_model import build_control_model
from inkjet.printing.closed_loop import run_job

BASE = {
    "grid": {"nx": 30, "ny": 30},
    "part": {"layers": 4},
    "controller": {"regions": [2, 2], "horizon": 3},
    "compare_open_loop": False,
}


def fits(**plant) -> list[float]:
    runs = run_job(JobConfig.model_validate({**BASE, "plant": plant}))
    return [record.fit.share for record in runs["dmpc"].layers]


def test_a_printer_that_is_the_model_is_predicted_exactly() -> None:
    """No droplet variation, no placement error, the model's flowability: the prediction
    𝒜 h + ℬ u of each layer from the true heights before it is the true heights after it
    (the scan adds the scanner's sampling, so the fit of a real run is held to the scans)."""
    exact = {
        "library": {"volume_sigma": 0.0, "width_sigma": 0.0, "placement_sigma": 0.0},
        "printer": {
            "flowability_factor": 1.0,
            "drop_levels_pl": {"volume_pl": 30.0, "max_drops": 20},
        },
    }
    job = JobConfig.model_validate({**BASE, "plant": exact})
    model = build_control_model(job)
    before = np.zeros(model.grid.n)
    for record in run_job(job)["dmpc"].layers:
        fit = layer_fit(model, before, record.pattern, record.heights)
        assert fit.share < 1e-12 and fit.rms_um < 1e-9, (record.layer, fit)
        assert record.fit is not None and record.fit.share < MISMATCH
        before = record.heights


def test_the_emulator_stays_below_the_mismatch_and_a_far_printer_is_warned_of(
    caplog: pytest.LogCaptureFixture,
) -> None:
    with caplog.at_level(logging.WARNING, logger="inkjet.model.flow"):
        near = fits()
    assert max(near) < MISMATCH and not caplog.records, near
    with caplog.at_level(logging.WARNING, logger="inkjet.model.flow"):
        far = fits(printer={"flowability_factor": 0.1})  # it flows ten times less
    assert max(far) > MISMATCH and min(far) > min(near), far
    warned = [r.getMessage() for r in caplog.records]
    assert warned and all("does not match the printer" in w for w in warned)
    assert "model.flowability" in warned[0] and np.isfinite(far).all()
