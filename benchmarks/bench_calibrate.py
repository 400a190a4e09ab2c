"""The model fitted to the printer: parameters recovered from the emulator, the calibration's
compute, and DMPC against open loop on a printer unlike the model — calibrated, adapting,
and on the default model — over several seeds (medians).

    uv run python benchmarks/bench_calibrate.py [--seeds 5]
"""

from __future__ import annotations

import argparse
import logging
import statistics
import sys
import time
from pathlib import Path

import numpy as np
from inkjet.config import JobConfig
from inkjet.job import build_library
from inkjet.mpc.job_model import build_control_model
from inkjet.printing.calibrate import calibrate
from inkjet.printing.closed_loop import print_part

from common import machine_line

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
from unlike_printer import UnlikePrinter

UNLIKE = {
    "grid": {"nx": 40, "ny": 40},
    "part": {"layers": 6},
    "controller": {"horizon": 5},
    "plant": {"printer": {"drop_levels_pl": {"volume_pl": 156.25, "max_drops": 6}}},
}


def recovery(seed: int, factor: float, size: int = 100) -> tuple[list[float], float]:
    """Per parameter, fitted over true − 1 on the emulator; and the calibration's seconds."""
    job = JobConfig.model_validate(
        {"seed": seed, "grid": {"nx": size, "ny": size},
         "plant": {"printer": {"flowability_factor": factor}}}
    )  # fmt: skip
    library = build_library(job)
    begun = time.process_time()
    fitted = calibrate(job, layers=3).fit.parameters
    seconds = time.process_time() - begun
    f, w = library.volume_factors, library.widths
    assert w is not None
    sigma_p = job.plant.library.placement_sigma
    width = np.sqrt((f * w**2).sum() / f.sum() + sigma_p**2 + 1 / 12)
    truth = np.array([job.model.flowability * factor, library.mean_volume_factor(), width])
    return list(fitted.vector() / truth - 1), seconds


def unlike_errors(seed: int, layers: int, drift: float, settled: bool) -> dict[str, float]:
    """‖e‖₂ of open loop, DMPC on the default model, calibrated, and adapting."""
    config = {**UNLIKE, "seed": seed, "part": {"layers": layers}}
    base = JobConfig.model_validate(config)
    model = build_control_model(base)

    def printer(draws: int) -> UnlikePrinter:
        return UnlikePrinter(model.grid, model.bitmap, draws, drift=drift, settled=settled)

    calibration = calibrate(base, layers=3, plant=printer(seed + 1000))  # another bed
    runs = {
        "ol": ({}, "ol"),
        "dmpc": ({}, "dmpc"),
        "calibrated": (calibration.fit.parameters.as_settings(), "dmpc"),
        "adapting": ({"adapt": True}, "dmpc"),
    }
    errors = {}
    for name, (settings, kind) in runs.items():
        job = JobConfig.model_validate({**config, "model": settings})
        errors[name] = print_part(build_control_model(job), printer(seed), kind).tracking_error()
    return errors


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=5)
    args = parser.parse_args()
    logging.disable(logging.WARNING)  # the default model's mismatch warnings, every layer
    print(machine_line())
    seeds = range(args.seeds)

    seconds = []
    for factor in (0.7, 1.2):
        results = [recovery(seed, factor) for seed in seeds]
        print(f"\nemulator 100 × 100, flowability_factor {factor}, 3 layers: fitted / true − 1")
        for i, name in enumerate(["flowability", "volume gain", "droplet width"]):
            values = [r[0][i] for r in results]
            worst = max(values, key=abs)
            print(f"  {name:14s} median {statistics.median(values):+.2%}, worst {worst:+.2%}")
        seconds += [r[1] for r in results]
    print(
        "  calibration compute (3 layers printed and fitted): "
        f"median {statistics.median(seconds):.2f} s, max {max(seconds):.2f} s"
    )

    cases = [
        ("unlike printer, 6 layers", 6, 0.0, False),
        ("unlike printer, 12 layers", 12, 0.0, False),
        ("unlike printer, 12 layers, nozzles −1 %/layer", 12, 0.01, False),
        ("unlike printer, settled (blur of new liquid only), 6 layers", 6, 0.0, True),
    ]
    for title, layers, drift, settled in cases:
        rows = [unlike_errors(seed, layers, drift, settled) for seed in seeds]
        print(f"\n{title}: ‖e‖₂ (mm) and against open loop, median of {len(rows)} seeds")
        for name in rows[0]:
            errors = [r[name] for r in rows]
            ratios = [r[name] / r["ol"] for r in rows]
            low, mid, high = min(ratios) - 1, statistics.median(ratios) - 1, max(ratios) - 1
            against = "" if name == "ol" else f"  {mid:+.1%} vs OL ({low:+.1%} … {high:+.1%})"
            print(f"  {name:11s} {statistics.median(errors):.4f}{against}")


if __name__ == "__main__":
    main()
