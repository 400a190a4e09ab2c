"""Which live worker holds which region: balanced, and moving as few regions as possible.

Any worker can hold any region (every worker can build every region from the job), so the
only goals are an even load — at most ⌈regions / workers⌉ each — and keeping regions where
they are, since a moved region has to be built again by its new worker.
"""

from __future__ import annotations


def balance(
    regions: list[int], workers: list[str], previous: dict[int, str] | None = None
) -> dict[int, str]:
    """Region → worker over ``workers`` (non-empty), keeping ``previous`` owners when fair."""
    if not workers:
        raise ValueError("cannot assign regions without a live worker")
    previous = previous or {}
    quota = -(-len(regions) // len(workers))
    load = dict.fromkeys(sorted(workers), 0)
    assignment: dict[int, str] = {}
    for region in regions:
        owner = previous.get(region)
        if owner in load and load[owner] < quota:
            assignment[region] = owner
            load[owner] += 1
    for region in regions:
        if region not in assignment:
            owner = min(load, key=lambda w: (load[w], w))
            assignment[region] = owner
            load[owner] += 1
    return dict(sorted(assignment.items()))


def regions_of(assignment: dict[int, str], worker: str) -> list[int]:
    return [region for region, owner in assignment.items() if owner == worker]
