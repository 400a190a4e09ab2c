"""Tracking with a real head's drop levels: ‖e‖₂ of open loop and DMPC on the T-shape.

The default job (60 × 60, 5 layers, N = 5, the same seed and printer draws throughout),
printed with continuous volumes, with a coarse level set (0 … 6 drops of 156.25 pL) and a
fine one (0 … 24 drops of 39.0625 pL); the DMPC's pattern is put on the levels by error
diffusion along the path, and the next layer's MPC sees the scan::

    uv run python benchmarks/drop_levels.py
"""

from __future__ import annotations

from inkjet.closed_loop import run_job
from inkjet.config import JobConfig

LEVEL_SETS = {
    "continuous": None,
    "fine: 0 … 24 × 39.0625 pL": {"volume_pl": 39.0625, "max_drops": 24},
    "coarse: 0 … 6 × 156.25 pL": {"volume_pl": 156.25, "max_drops": 6},
}


def main() -> None:
    print(f"{'drop levels':<28} {'OL ‖e‖₂':>9} {'DMPC ‖e‖₂':>10} {'DMPC vs OL':>11}")
    for name, levels in LEVEL_SETS.items():
        job = JobConfig.model_validate({"plant": {"printer": {"drop_levels_pl": levels}}})
        runs = run_job(job)
        ol, dmpc = runs["ol"].tracking_error(), runs["dmpc"].tracking_error()
        print(f"{name:<28} {ol:9.3f} {dmpc:10.3f} {100 * (1 - dmpc / ol):10.1f} %")


if __name__ == "__main__":
    main()
