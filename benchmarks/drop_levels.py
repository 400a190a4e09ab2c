"""Tracking with a real head's drop levels, on the T-shape and on a cone sliced from an STL:
‖e‖₂ of open loop and DMPC, same seed and printer draws throughout.

Three level sets: continuous volumes, a fine set (0 … 24 drops of 39.0625 pL) and a coarse
one (0 … 6 drops of 156.25 pL); the DMPC's pattern is put on the levels by error diffusion
along the path, and the next layer's MPC sees the scan. The T-shape is the default job
(60 × 60, 5 layers, N = 5); the cone (radius 3 mm, 0.36 mm high, 12 layers) is printed on
the same grid and drawn layer by layer in ``docs/cone-layers.png`` (fine levels)::

    uv run python benchmarks/drop_levels.py
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import trimesh
from inkjet.config import JobConfig
from inkjet.mpc.job_model import build_control_model
from inkjet.printing.closed_loop import run_job
from inkjet.printing.plots import layer_profiles_figure

LEVEL_SETS = {
    "continuous": None,
    "fine: 0 … 24 × 39.0625 pL": {"volume_pl": 39.0625, "max_drops": 24},
    "coarse: 0 … 6 × 156.25 pL": {"volume_pl": 156.25, "max_drops": 6},
}
FIGURE = Path(__file__).resolve().parents[1] / "docs" / "cone-layers.png"


def main() -> None:
    cone = Path(tempfile.mkdtemp(prefix="drop-levels-")) / "cone.stl"
    trimesh.creation.cone(radius=3.0, height=0.36, sections=96).export(cone)
    parts = {"T-shape": {}, "cone (STL)": {"shape": str(cone), "layers": 12}}
    print(f"{'part':<12} {'drop levels':<28} {'OL ‖e‖₂':>9} {'DMPC ‖e‖₂':>10} {'DMPC vs OL':>11}")
    for part_name, part in parts.items():
        for name, levels in LEVEL_SETS.items():
            job = JobConfig.model_validate(
                {"part": part, "plant": {"printer": {"drop_levels_pl": levels}}}
            )
            runs = run_job(job)
            ol, dmpc = runs["ol"].tracking_error(), runs["dmpc"].tracking_error()
            print(
                f"{part_name:<12} {name:<28} {ol:9.3f} {dmpc:10.3f} {100 * (1 - dmpc / ol):10.1f} %"
            )
            if part_name.startswith("cone") and name.startswith("fine"):
                model = build_control_model(job)
                references = [model.reference(k + 1) for k in range(job.part.layers)]
                layer_profiles_figure(runs, references, model.grid, FIGURE)
    print(f"cone, fine levels, layer by layer: {FIGURE}")


if __name__ == "__main__":
    main()
