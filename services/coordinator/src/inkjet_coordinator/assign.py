"""Which live worker holds which regions: one rectangle of regions each, kept where it was.

A worker's regions are its share, and its sweeps cover their bounding rectangle plus the
halo on every side, so the regions go out as the tiles of the job's tiling
(:meth:`inkjet.mpc.job_model.ControlModel.tiles`), one per worker; the halo is then paid once
per tile, not once per region. With fewer workers than tiles, each worker takes a run of
consecutive tiles. A share is cheap to build, so a worker joining or leaving may move
every tile; the tiles keep their previous owners where that is still fair.
"""

from __future__ import annotations

from inkjet.model.tiling import deal


def balance(
    tiles: list[list[int]], workers: list[str], previous: dict[int, str] | None = None
) -> dict[int, str]:
    """Region → worker over ``workers`` (non-empty): each worker one run of ``tiles``
    (the regions of each tile, in tile order), one tile each if there are enough."""
    if not workers:
        raise ValueError("cannot assign regions without a live worker")
    previous = previous or {}
    runs = deal(tiles, len(workers))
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
