"""Why DMPC with N = 5 can track worse than N = 3 on the paper's 5-layer part.

Prints the error ‖h_k − r_k‖₂ (mm) after every layer k of the T-shape at 40 × 40, for
N = 1, 3 and 5, once with the paper's 5 layers and once with 10. The layers a job shares
with a longer one are printed identically (the references run on past the last layer), so
the difference at the end is the horizon reaching past the part::

    uv run python benchmarks/horizon_end.py
"""

from __future__ import annotations

import numpy as np
from inkjet.mpc.job_model import build_control_model
from inkjet.printing.closed_loop import run_job
from inkjet.printing.reproduce import cell_job


def main() -> None:
    for layers in (5, 10):
        print(f"\n{layers} layers, 40 × 40, DMPC: ‖h_k − r_k‖₂ (mm) after layer k")
        print("  N   " + " ".join(f"{k:>6}" for k in range(1, layers + 1)))
        for horizon in (1, 3, 5):
            job = cell_job(40, "dmpc", horizon, 0)
            job = job.model_copy(update={"part": job.part.model_copy(update={"layers": layers})})
            model = build_control_model(job)
            run = run_job(job)["dmpc"]
            errors = [
                float(np.linalg.norm(r.heights - model.reference(k + 1)))
                for k, r in enumerate(run.layers)
            ]
            print(f"  {horizon}   " + " ".join(f"{e:6.3f}" for e in errors))


if __name__ == "__main__":
    main()
