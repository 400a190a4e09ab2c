"""Printer-ready layers: a greyscale PNG of drop-level indices and a JSON sidecar per layer.

A printer's raster image processor takes, per layer, how many drops (which level) each
node gets. With drop levels set (``plant.printer.drop_levels_pl``) every printed layer is
also written as ``layer_NNN_levels.png`` — one pixel per node, pixel value = level index
(8-bit, 16-bit beyond 256 levels), row 0 = y 0 and column 0 = x 0, the orientation of the
part masks — and ``layer_NNN_levels.json``: the layer, the grid, its pitch, the levels in
pL and the printing path. The indices are those the plant prints: the controller's pattern
put on the levels by error diffusion along the path (:func:`inkjet.model.levels.diffuse`).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from inkjet.config import JobConfig
from inkjet.model.grid import Grid
from inkjet.model.levels import as_array, diffuse
from inkjet.model.path import printing_path

FORMAT = "inkjet-dmpc drop levels v1"


@dataclass(frozen=True)
class LevelBitmap:
    """How a job's layers become level bitmaps."""

    grid: Grid
    levels: np.ndarray  # pL, increasing from 0
    path_kind: str
    path: np.ndarray

    @classmethod
    def of(cls, job: JobConfig) -> LevelBitmap | None:
        """The job's bitmaps, or None when it prints continuous volumes."""
        levels = job.plant.printer.drop_levels_pl
        if levels is None:
            return None
        grid = Grid(job.grid.nx, job.grid.ny, *job.grid.pitch_xy)
        path = printing_path(job.model.path, grid)
        return cls(grid, as_array(levels), job.model.path, path)

    def indices(self, pattern: np.ndarray) -> np.ndarray:
        """Level index per node (n,) of what the head jets for ``pattern`` (pL by node)."""
        printed = diffuse(np.clip(pattern, 0.0, None), self.levels, self.path)
        return np.searchsorted(self.levels, printed)

    def jetted(self, pattern: np.ndarray) -> np.ndarray:
        """The volumes (pL by node) the head jets for ``pattern``: each node's level."""
        return self.levels[self.indices(pattern)]

    def write(self, png: Path, pattern: np.ndarray, layer: int) -> None:
        """The PNG and, beside it, its JSON sidecar."""
        image = self.grid.to_map(self.indices(pattern))
        dtype = np.uint8 if self.levels.size <= 256 else np.uint16
        png.parent.mkdir(parents=True, exist_ok=True)
        Image.fromarray(image.astype(dtype)).save(png)
        sidecar = {
            "format": FORMAT,
            "layer": layer,
            "nx": self.grid.nx,
            "ny": self.grid.ny,
            "pitch_mm": self.grid.pitch_mm,
            "levels_pl": self.levels.tolist(),
            "path": self.path_kind,
            "orientation": "pixel (row y, column x) is node (x, y); row 0 is y = 0",
        }
        png.with_suffix(".json").write_text(json.dumps(sidecar, indent=2))


def read(png: Path) -> tuple[np.ndarray, dict[str, Any]]:
    """(level index map (ny, nx), sidecar) of a written bitmap."""
    sidecar = json.loads(png.with_suffix(".json").read_text())
    if sidecar.get("format") != FORMAT:
        raise ValueError(f"{png}: not a {FORMAT} bitmap")
    indices = np.asarray(Image.open(png), dtype=np.int64)
    if indices.shape != (sidecar["ny"], sidecar["nx"]):
        raise ValueError(
            f"{png}: {indices.shape} pixels, the sidecar says {sidecar['ny']} × {sidecar['nx']}"
        )
    return indices, sidecar


def volumes(png: Path) -> np.ndarray:
    """The volume map (ny, nx) in pL a written bitmap asks for."""
    indices, sidecar = read(png)
    return np.asarray(sidecar["levels_pl"])[indices]
