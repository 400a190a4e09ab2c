"""Drop levels: a real printhead gives each node a whole number of drops, not any volume.

The controller's pattern is continuous; :func:`diffuse` turns it into the head's levels by
error diffusion along the printing path: each node gets the level nearest to its command
plus the rounding error carried from the node printed before it, and passes its own
rounding error on. The layer's volume is therefore kept to within half a level step
(unless the command runs past the top level), and the next layer's MPC sees in the scan
whatever rounding left.
"""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from inkjet import _kernels


class DropSizes(BaseModel):
    """``0 … max_drops`` drops of ``volume_pl`` each, the levels of a binary head."""

    model_config = ConfigDict(extra="forbid")

    volume_pl: float = Field(gt=0, description="volume of one drop (pL)")
    max_drops: int = Field(ge=1, le=10_000, description="most drops one node gets per layer")

    @property
    def levels(self) -> np.ndarray:
        return self.volume_pl * np.arange(self.max_drops + 1, dtype=float)


def check_levels(levels: list[float]) -> list[float]:
    """Levels must start at 0 (a node may get nothing) and increase strictly."""
    if not levels or levels[0] != 0.0:
        raise ValueError(f"drop levels must start at 0 pL (no drop), got {levels[:3]}")
    if not np.isfinite(levels).all():
        raise ValueError("drop levels must be finite")
    falling = np.flatnonzero(np.diff(levels) <= 0)
    if falling.size:
        k = int(falling[0]) + 1
        raise ValueError(
            f"drop levels must increase strictly: level {k} ({levels[k]:g} pL) is not above "
            f"level {k - 1} ({levels[k - 1]:g} pL)"
        )
    return levels


Levels = list[float] | DropSizes
"""A head's levels: the list of volumes (pL), or a drop size and the most drops per node."""


def as_array(levels: Levels) -> np.ndarray:
    return levels.levels if isinstance(levels, DropSizes) else np.asarray(levels, dtype=float)


def diffuse(pattern: np.ndarray, levels: np.ndarray, path: np.ndarray) -> np.ndarray:
    """``pattern`` (pL by node) on ``levels``, by error diffusion in ``path`` order."""
    pattern = np.ascontiguousarray(pattern, dtype=float)
    out = np.empty_like(pattern)
    _kernels.diffuse(
        pattern, np.ascontiguousarray(levels, dtype=float),
        np.ascontiguousarray(path, dtype=np.int64), out,
    )  # fmt: skip
    return out
