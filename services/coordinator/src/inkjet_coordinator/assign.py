"""Which live worker holds which regions: an even load, and each worker's regions adjacent.

A worker's regions are its share, and its sweeps cover the rows of all of them plus the
halo, so the regions are dealt out in consecutive runs of the row-major region order:
shares are then bands of rows, and the halo is paid once per share, not once per region.
Loads differ by at most one region. A share is cheap to build, so a worker joining or
leaving may move every run; the runs keep their previous owners where that is still fair.
"""

from __future__ import annotations


def balance(
    regions: list[int], workers: list[str], previous: dict[int, str] | None = None
) -> dict[int, str]:
    """Region → worker over ``workers`` (non-empty): consecutive runs of ``regions``."""
    if not workers:
        raise ValueError("cannot assign regions without a live worker")
    previous = previous or {}
    ordered = sorted(regions)
    count = min(len(workers), len(ordered))
    size, extra = divmod(len(ordered), count)
    runs, start = [], 0
    for k in range(count):
        end = start + size + (k < extra)
        runs.append(ordered[start:end])
        start = end
    free = sorted(workers)
    owners: list[str | None] = []
    for run in runs:  # a run stays with the worker that held most of it, if still free
        held = [previous.get(r) for r in run]
        best = max(free, key=lambda w: (held.count(w), -free.index(w)), default=None)
        if best is not None and held.count(best) > 0:
            owners.append(best)
            free.remove(best)
        else:
            owners.append(None)
    for k, owner in enumerate(owners):
        if owner is None:
            owners[k] = free.pop(0)
    return {r: owners[k] for k, run in enumerate(runs) for r in run}  # type: ignore[misc]


def regions_of(assignment: dict[int, str], worker: str) -> list[int]:
    return [region for region, owner in sorted(assignment.items()) if owner == worker]
