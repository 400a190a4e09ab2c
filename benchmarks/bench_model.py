"""Time to build the centralized controller's model (step windows + lifted 𝒜, ℬ).

DMPC needs none of it: it applies the step model by sweeps (``bench_kernel.py``). Target:
≤ 5 s for 100 × 100. Run: ``uv run python benchmarks/bench_model.py``.
"""

from __future__ import annotations

import statistics
import time

from inkjet.job import build_library
from inkjet.mpc.job_model import build_control_model

from common import job_at, machine_line

TARGET_SECONDS = 5.0


def main() -> None:
    print(f"model build, {machine_line()}")
    print(f"{'size':>8} {'median s':>9} {'nnz(𝒜)/n':>10} {'nnz(ℬ)/n':>10}")
    for size in (40, 60, 80, 100):
        job = job_at(size)
        library = build_library(job)
        times = []
        for _ in range(3):
            start = time.perf_counter()
            model = build_control_model(job, library)
            model.lifted  # noqa: B018 - built on first use; this is the build timed
            times.append(time.perf_counter() - start)
        n = model.grid.n
        median = statistics.median(times)
        print(
            f"{size:>4}²    {median:9.2f} {model.lifted.A.nnz / n:10.1f} "
            f"{model.lifted.B.nnz / n:10.1f}"
        )
    verdict = "meets" if median <= TARGET_SECONDS else "MISSES"
    print(f"100×100 build {median:.2f} s: {verdict} the ≤ {TARGET_SECONDS:g} s target")


if __name__ == "__main__":
    main()
