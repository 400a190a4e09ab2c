"""The model fitted to a printer: parameters recovered where they are known, a closed loop
that beats open loop on a printer unlike the model once calibrated or adapting, and a
calibration that cannot identify the model saying so and writing nothing."""

from __future__ import annotations

import logging

import numpy as np
import pytest
import yaml
from helpers import job_config
from inkjet.calibration.fit import (
    WIDTH_RANGE,
    LayerEvidence,
    LayerPredictor,
    Parameters,
    fit,
    refitted,
)
from inkjet.config import JobConfig, load_job, scaled
from inkjet.job import build_library
from inkjet.mpc.job_model import build_control_model
from inkjet.printing.calibrate import CalibrationError, calibrate, write
from inkjet.printing.closed_loop import print_part
from unlike_printer import UnlikePrinter

LEVELS = {"drop_levels_pl": {"volume_pl": 156.25, "max_drops": 6}}
UNLIKE_JOB = {  # the stand-in of the issue: 40 × 40 T-shape, N = 5, 6 × 156.25 pL
    "grid": {"nx": 40, "ny": 40},
    "part": {"layers": 6},
    "controller": {"horizon": 5},
    "plant": {"printer": LEVELS},
}


def test_a_fit_to_the_models_own_predictions_recovers_its_parameters_per_axis() -> None:
    """Scans made by ĥ(θ) itself, on a grid whose pitches differ: the fit from another
    start finds θ, each axis's K and width apart, to the solver's tolerance."""
    config = job_config(grid={"nx": 30, "ny": 24, "pitch_mm": [0.1, 0.16]}, part={"layers": 3})
    model = build_control_model(config)
    predictor = LayerPredictor.of_model(model)
    truth = Parameters((0.03, 0.12), 0.9, (0.6, 0.45))
    rng = np.random.default_rng(3)
    layers, before = [], np.zeros(model.grid.n)
    for layer in range(3):
        jetted = model.open_loop_pattern(layer) * rng.uniform(0.5, 1.5, model.grid.n)
        evidence = LayerEvidence(before, jetted, np.zeros(model.grid.n))
        scan = predictor.predict(truth, [evidence])[:, 0]
        layers.append(LayerEvidence(before, jetted, scan))
        before = scan
    fitted = fit(predictor, layers, Parameters((0.1, 0.1), 1.0, (0.4, 0.4)))
    np.testing.assert_allclose(fitted.parameters.vector(), truth.vector(), rtol=1e-5)
    assert max(fitted.rms_um) < 1e-4 < min(fitted.start_rms_um)
    assert fitted.unidentified() == []


def test_the_predictor_is_the_control_model_with_the_fitted_settings() -> None:
    """ĥ(θ) of the fit is what a job with those model settings predicts: one model."""
    model = build_control_model(job_config(grid={"nx": 20, "ny": 20}, part={"layers": 2}))
    parameters = Parameters(0.07, 0.93, 0.55)
    h = np.random.default_rng(0).uniform(0, 0.03, model.grid.n)
    u = model.open_loop_pattern(1)
    evidence = LayerEvidence(h, u, h)
    from_fit = LayerPredictor.of_model(model).predict(parameters, [evidence])[:, 0]
    np.testing.assert_allclose(refitted(model, parameters).predict(h, u), from_fit, rtol=1e-13)
    rebuilt = build_control_model(job_config(grid={"nx": 20, "ny": 20}, part={"layers": 2},
                                      model=parameters.as_settings()))  # fmt: skip
    np.testing.assert_allclose(rebuilt.predict(h, u), from_fit, rtol=1e-13)


def test_the_emulators_parameters_are_recovered_within_five_per_cent() -> None:
    """The emulator's K is the model's × flowability_factor, its gain the library's mean
    volume factor; the width the scans see is the droplets' (volume-weighted RMS σ) with
    the placement error and the scanner's averaging over a cell (1/12 node²) added."""
    config = job_config(grid={"nx": 100, "ny": 100}, plant={"printer": {"flowability_factor": 0.7}})
    library = build_library(config)
    fitted = calibrate(config, layers=3).fit.parameters
    factors, widths = library.volume_factors, library.widths
    assert widths is not None
    placement = config.plant.library.placement_sigma
    width = np.sqrt((factors * widths**2).sum() / factors.sum() + placement**2 + 1 / 12)
    truth = Parameters(0.1 * 0.7, library.mean_volume_factor(), float(width))
    np.testing.assert_allclose(fitted.vector(), truth.vector(), rtol=0.05)


def closed_loop(settings: dict, kind: str, seed: int = 0, **printer: object) -> float:
    config = JobConfig.model_validate({**UNLIKE_JOB, "model": settings, "seed": seed})
    model = build_control_model(config)
    plant = UnlikePrinter(model.grid, model.bitmap, seed, **printer)
    return print_part(model, plant, kind).tracking_error()


@pytest.fixture(autouse=True)
def _quiet_model_warnings(caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.ERROR, logger="inkjet.model.flow")


def test_after_calibration_dmpc_beats_open_loop_on_a_printer_unlike_the_model() -> None:
    """The issue's printer: on the default model DMPC is worse than open loop; calibrated
    on that printer (another seed's draws), at least 15 % better."""
    config = JobConfig.model_validate(UNLIKE_JOB)
    model = build_control_model(config)
    printer = UnlikePrinter(model.grid, model.bitmap, seed=1)
    calibration = calibrate(config, layers=3, plant=printer)
    assert calibration.fit.unidentified() == []
    fitted = calibration.fit.parameters
    assert fitted.volume_gain == pytest.approx(0.95, rel=0.02)  # the printer's gain
    open_loop = closed_loop({}, "ol")
    assert closed_loop({}, "dmpc") > open_loop  # the default model: worse than open loop
    assert closed_loop(fitted.as_settings(), "dmpc") < 0.85 * open_loop


def test_adapting_from_the_default_model_beats_open_loop_and_follows_a_drift() -> None:
    """12 layers on the unlike printer whose nozzles lose 1 % a layer: adapting DMPC is
    ≥ 10 % better than open loop and better than DMPC on the default model; its gain
    follows the printer's down."""
    config = JobConfig.model_validate(
        {**UNLIKE_JOB, "part": {"layers": 12}, "model": {"adapt": True}}
    )
    model = build_control_model(config)
    printer = UnlikePrinter(model.grid, model.bitmap, 0, drift=0.01)
    adapting = print_part(model, printer, "dmpc")
    gains = [r.adapted["volume_gain"] for r in adapting.layers if r.adapted]
    assert len(gains) == 12 and gains[-1] < gains[1] - 0.05 and gains[-1] < 0.9
    fixed = {**UNLIKE_JOB, "part": {"layers": 12}}
    open_loop = closed_loop_12(fixed, "ol")
    assert adapting.tracking_error() < 0.9 * open_loop
    assert adapting.tracking_error() < 0.9 * closed_loop_12(fixed, "dmpc")


def closed_loop_12(config: dict, kind: str) -> float:
    model = build_control_model(JobConfig.model_validate(config))
    plant = UnlikePrinter(model.grid, model.bitmap, 0, drift=0.01)
    return print_part(model, plant, kind).tracking_error()


def test_a_uniform_layer_on_a_flat_bed_is_not_identified_and_nothing_is_written(
    tmp_path,
) -> None:
    """The whole bed printed at one volume, one layer, scans of 15 µm noise: only the
    droplets' own variation and the bed's border hold slopes, too little to tell the
    flowability from the width — said, which and why, and no job written. The same
    scanner on a part with edges, varied volumes and three layers identifies both."""
    from PIL import Image

    mask = tmp_path / "bed.png"
    Image.new("L", (30, 30), 0).save(mask)  # dark everywhere: the whole bed printed
    noisy = {"scanner": {"noise_sigma_um": 15.0}}
    config = job_config(
        grid={"nx": 30, "ny": 30}, part={"shape": str(mask), "layers": 2}, plant=noisy
    )
    calibration = calibrate(config, layers=1, variation=0.0)
    lines = calibration.fit.unidentified()
    assert [line.split(":")[0] for line in lines] == ["flowability", "droplet width"], lines
    out = tmp_path / "calibrated.yaml"
    with pytest.raises(CalibrationError, match="no job was written"):
        write(calibration, out, tmp_path / "report")
    assert not out.exists() and (tmp_path / "report" / "calibration.json").exists()
    with_edges = job_config(grid={"nx": 60, "ny": 60}, part={"layers": 3}, plant=noisy)
    assert calibrate(with_edges, layers=3, variation=0.5).fit.unidentified() == []


def test_scans_too_noisy_are_said_to_be() -> None:
    config = job_config(grid={"nx": 30, "ny": 30}, part={"layers": 1},
                 plant={"scanner": {"noise_sigma_um": 60.0}})  # fmt: skip
    lines = calibrate(config, layers=1).fit.unidentified()
    assert lines and all("not identified" in line for line in lines), lines


@pytest.mark.parametrize(
    ("layers", "variation", "message"),
    [(0, 0.5, "layers: a calibration prints 1 to part.layers"),
     (6, 0.5, "layers: a calibration prints 1 to part.layers \\(5\\)"),
     (2, 1.0, "variation must be ≥ 0 and < 1")],
)  # fmt: skip
def test_bad_calibration_settings_are_refused(layers: int, variation: float, message: str) -> None:
    with pytest.raises(CalibrationError, match=message):
        calibrate(job_config(), layers=layers, variation=variation)


def test_the_calibrated_job_keeps_the_emulated_printer(tmp_path) -> None:
    """The written job loads, holds the fit, and its emulator's K (model × factor) is the
    old one's: calibrating changes the model, not the printer."""
    config = job_config(grid={"nx": 30, "ny": 30}, part={"layers": 3})
    calibration = calibrate(config, layers=2)
    out = tmp_path / "calibrated.yaml"
    write(calibration, out, tmp_path / "report")
    calibrated = load_job(out)
    assert calibrated.model.flowability == pytest.approx(calibration.fit.parameters.flowability)
    assert (
        calibrated.model.droplet_width is not None
        and calibrated.model.droplet_width > WIDTH_RANGE[0]
    )
    before = scaled(config.model.flowability, config.plant.printer.flowability_factor)
    after = scaled(calibrated.model.flowability, calibrated.plant.printer.flowability_factor)
    assert after == pytest.approx(before, rel=1e-12)
    report = yaml.safe_load((tmp_path / "report" / "calibration.json").read_text())
    assert len(report["layers"]) == 2 and report["unidentified"] == []
    assert all(r["rms_um_fitted"] <= r["rms_um_before"] + 1e-9 for r in report["layers"])
