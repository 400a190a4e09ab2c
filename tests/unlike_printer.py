"""A printer and scanner whose physics are not the model's, to judge what fits the model.

Written from docs/printers.md alone, as a lab's own printer would be: it jets the level
bitmaps' whole drops, each nozzle (a row of the bed) with a gain of its own around
``gain``, each drop ±``drop_sigma`` more or less; a drop lands on its node, and the layer's
new liquid spreads by a volume-keeping 3 × 3 blur (weights [b, 1 − 2b, b] along each axis,
what would fall off the bed staying put) — its only flow, moving the material below with
it (or not: ``settled``). The scanner adds ``noise_um`` of white noise. Optionally the
nozzles drift: their gains fall by ``drift`` per layer. Every draw comes from ``seed`` and
the layer.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from inkjet.model.droplet import PICOLITRE_MM3
from inkjet.model.grid import Grid
from inkjet.plant.bitmaps import LevelBitmap

STREAM = 0x5EED


@dataclass
class UnlikePrinter:
    grid: Grid
    bitmap: LevelBitmap
    seed: int
    gain: float = 0.95
    nozzle_sigma: float = 0.02
    drop_sigma: float = 0.03
    blur: float = 0.1
    noise_um: float = 0.3
    drift: float = 0.0
    settled: bool = False  # True: the blur moves the new layer's liquid only
    heights: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        self.heights = np.zeros(self.grid.n)
        rng = np.random.default_rng([self.seed, STREAM])
        self.nozzle_gains = self.gain * (1 + self.nozzle_sigma * rng.standard_normal(self.grid.ny))

    def print_layer(
        self, pattern: np.ndarray, layer: int, patience: float | None = None
    ) -> np.ndarray:
        """Print ``pattern`` (pL by node) as the bitmap's drops; the scan after it (mm)."""
        g = self.grid
        rng = np.random.default_rng([self.seed, layer, STREAM])
        drop = float(self.bitmap.levels[1])
        drops = np.rint(self.bitmap.jetted(pattern) / drop)
        spread = self.drop_sigma * np.sqrt(drops) * rng.standard_normal(g.n)
        gains = np.repeat(self.nozzle_gains * (1 - self.drift * layer), g.nx)
        volume = gains * drop * (drops + spread)
        new = g.to_map(volume * PICOLITRE_MM3 / g.cell_area)
        if self.settled:
            self.heights = self.heights + _blurred(new, self.blur).ravel()
        else:
            self.heights = _blurred(g.to_map(self.heights) + new, self.blur).ravel()
        return self.heights + self.noise_um * 1e-3 * rng.standard_normal(g.n)


def _blurred(layer: np.ndarray, b: float) -> np.ndarray:
    """[b, 1 − 2b, b] along both axes, keeping all volume on the bed."""
    for axis in (0, 1):
        kept = (1 - 2 * b) * layer
        up = np.roll(layer, 1, axis) * b
        down = np.roll(layer, -1, axis) * b
        first = [slice(None)] * 2
        last = [slice(None)] * 2
        first[axis], last[axis] = 0, -1
        up[tuple(first)] = b * layer[tuple(first)]  # nothing flows in from off the bed
        down[tuple(last)] = b * layer[tuple(last)]
        layer = kept + up + down
    return layer
