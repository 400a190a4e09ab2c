"""Part footprints: which nodes a part covers, from a built-in shape or a PNG mask.

A mask is a boolean ``(ny, nx)`` image, row ``iy`` and column ``ix`` for node ``(ix, iy)``
(image row 0 is y = 0). Every layer prints the same footprint, so after L layers the
reference height is ``L · layer_height`` on the mask and 0 elsewhere.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from inkjet.grid import Grid


class MaskError(ValueError):
    """A mask file that is missing, unreadable, empty or the wrong size for the grid."""


def t_shape(nx: int, ny: int) -> np.ndarray:
    """The paper's T (Fig. 6): a bar across the top and a stem down the middle."""
    x = (np.arange(nx) + 0.5) / nx
    y = (np.arange(ny) + 0.5) / ny
    xx, yy = np.meshgrid(x, y)
    bar = (xx > 0.15) & (xx < 0.85) & (yy > 0.15) & (yy < 0.40)
    stem = (xx > 0.38) & (xx < 0.62) & (yy >= 0.40) & (yy < 0.85)
    return bar | stem


def square(nx: int, ny: int) -> np.ndarray:
    """A centred square (rectangle on non-square grids) leaving a 15 % margin."""
    x = (np.arange(nx) + 0.5) / nx
    y = (np.arange(ny) + 0.5) / ny
    xx, yy = np.meshgrid(x, y)
    return (xx > 0.15) & (xx < 0.85) & (yy > 0.15) & (yy < 0.85)


SHAPES = {"t-shape": t_shape, "square": square}


def load_mask(path: Path, nx: int, ny: int) -> np.ndarray:
    """Read a PNG with one pixel per node; pixels darker than mid-grey are printed."""
    from matplotlib import image

    if not path.is_file():
        raise MaskError(f"part.shape: no mask file at {path} (or use one of {sorted(SHAPES)})")
    try:
        pixels = np.asarray(image.imread(path), dtype=float)
    except Exception as err:
        raise MaskError(f"part.shape: {path} is not a readable PNG image ({err})") from None
    if pixels.ndim == 3:
        pixels = pixels[..., :3].mean(axis=2)
    if pixels.shape != (ny, nx):
        raise MaskError(
            f"part.shape: mask {path} is {pixels.shape[1]} × {pixels.shape[0]} pixels "
            f"but the grid is {nx} × {ny} nodes; they must match"
        )
    mask = pixels < 0.5
    if not mask.any():
        raise MaskError(f"part.shape: mask {path} has no dark pixel, so nothing would be printed")
    return mask


def part_mask(shape: str, grid: Grid) -> np.ndarray:
    """The footprint by node (n,) for a built-in shape name or a mask file path."""
    if shape in SHAPES:
        return SHAPES[shape](grid.nx, grid.ny).ravel()
    return load_mask(Path(shape), grid.nx, grid.ny).ravel()
