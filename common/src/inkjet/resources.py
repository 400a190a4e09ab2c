"""What this machine has for a job: its cores, and memory estimates — a DMPC share's, and
whether a job fits this machine in one process.

A cluster refuses a job its workers cannot hold at admission (the coordinator's estimate per
worker, from :func:`share_bytes`); a print in one process holds the whole grid, so ``inkjet
validate`` and ``inkjet print`` refuse a job whose estimate exceeds the memory available
here, before allocating anything, rather than fail with numpy's allocation error part-way.
"""

from __future__ import annotations

import os

from inkjet.config import JobConfig

SHARE_BYTES_PER_NODE = 120
SHARE_BYTES_PER_NODE_AND_STEP = 160
"""Peak memory of a share per node of its tile, fixed and per horizon step: the sweep's
per-step arrays, the iterates kept between iterations and one iteration's temporaries.
Measured on a 1000 × 1000 bed (docs/benchmarks.md), rounded up."""

PRINT_BYTES_PER_NODE = 1100
"""Peak memory per node of ``inkjet print`` apart from the DMPC share's per-step arrays: the
plant (its droplets' stencils and sweep), the models, the records and the result maps.
Measured at 300² and 600², N = 5, with open loop beside DMPC (1.79 and 1.85 kB per node in
all, VmHWM), rounded up."""


def available_cores() -> int:
    """The cores this process may run on (its CPU affinity, which a container's limit sets)."""
    return len(os.sched_getaffinity(0))


def share_bytes(tile_nodes: int, horizon: int) -> int:
    """Estimated peak memory (bytes) of a share whose tile holds ``tile_nodes`` nodes."""
    return tile_nodes * (SHARE_BYTES_PER_NODE + SHARE_BYTES_PER_NODE_AND_STEP * horizon)


def print_bytes(job: JobConfig) -> int:
    """Estimated peak memory of printing ``job`` in one process."""
    nodes = job.grid.nx * job.grid.ny
    return nodes * (PRINT_BYTES_PER_NODE + SHARE_BYTES_PER_NODE_AND_STEP * job.controller.horizon)


def available_bytes() -> int:
    """The memory this machine can give a new process now (MemAvailable), else its total."""
    try:
        with open("/proc/meminfo") as meminfo:
            for line in meminfo:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


def memory_refusal(job: JobConfig, available: int | None = None) -> str:
    """Why ``job`` cannot be printed in one process here, or "" if it fits."""
    needed, have = print_bytes(job), available if available is not None else available_bytes()
    if needed <= have:
        return ""
    nodes = job.grid.nx * job.grid.ny
    return (
        f"grid.nx × grid.ny: {job.grid.nx} × {job.grid.ny} is {nodes:,} nodes, which need "
        f"about {needed / 2**30:,.1f} GiB to print in one process; this machine has "
        f"{have / 2**30:,.1f} GiB available. Print it on a cluster (`inkjet submit`), whose "
        "workers share the grid, or on a smaller grid"
    )
