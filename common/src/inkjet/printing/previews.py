"""Small copies of a bed's maps, for a viewer: a 1000 × 1000 layer is 8 MB a map, a preview
of it a few hundred kB, and a screen shows no more pixels anyway."""

from __future__ import annotations

import math

import numpy as np

PREVIEW_SIDE = 320
"""The longest side of a preview, in cells: a bed up to this size is shown cell by cell."""


def downsample(values: np.ndarray, side: int = PREVIEW_SIDE) -> np.ndarray:
    """``values`` (ny, nx) averaged over square blocks so neither side exceeds ``side``.

    Block means keep the volume of a height map (a block's mean height is what it holds);
    edge blocks that are cut short average only the cells they have.
    """
    if side < 1:
        raise ValueError(f"a preview needs at least 1 cell a side, got {side}")
    block = math.ceil(max(values.shape) / side)
    if block <= 1:
        return np.asarray(values, dtype=np.float64)
    starts = [np.arange(0, extent, block) for extent in values.shape]
    sums = np.add.reduceat(np.add.reduceat(values, starts[0], axis=0), starts[1], axis=1)
    counts = np.outer(
        *(np.diff(np.append(s, extent)) for s, extent in zip(starts, values.shape, strict=True))
    )
    return sums / counts
