"""Parts: which nodes each layer covers, from a built-in shape, a PNG mask, a folder of
per-layer masks, or an STL solid sliced at the layer height.

A mask is a boolean ``(ny, nx)`` image, row ``iy`` and column ``ix`` for node ``(ix, iy)``
(image row 0 is y = 0). A shape or one mask is a prism: every layer prints the same
footprint. A folder holds one mask per layer, numbered from 0 (``layer_000.png`` …). An STL
solid is placed centred on the bed with its lowest point at z = 0 and sliced through the
middle of every layer: a node is in layer k if the vertical line through its centre is
inside the solid at z = (k + ½) · layer height. After L layers the reference height of a
node is the layer height times the number of those L layers that cover it; past the part's
last layer the last slice repeats (the MPC's horizon looks on as if printing went on).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from inkjet.model.grid import Grid


class MaskError(ValueError):
    """A mask file that is missing, unreadable, empty or the wrong size for the grid."""


def t_shape(nx: int, ny: int) -> np.ndarray:
    """The paper's T (Fig. 6): a bar across the top and a stem down the middle."""
    xx, yy = _axes(nx, ny)
    bar = (xx > 0.15) & (xx < 0.85) & (yy > 0.15) & (yy < 0.40)
    stem = (xx > 0.38) & (xx < 0.62) & (yy >= 0.40) & (yy < 0.85)
    return bar | stem


def _axes(nx: int, ny: int) -> tuple[np.ndarray, np.ndarray]:
    """Node centres as fractions of the bed: x as a (1, nx) row, y as a (ny, 1) column.

    They broadcast to (ny, nx) in every comparison, so a mask costs its booleans only, not
    two float images of the bed (0.85 GB on a production tray).
    """
    return ((np.arange(nx) + 0.5) / nx)[None, :], ((np.arange(ny) + 0.5) / ny)[:, None]


def square(nx: int, ny: int) -> np.ndarray:
    """A centred square (rectangle on non-square grids) leaving a 15 % margin."""
    xx, yy = _axes(nx, ny)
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


@dataclass(frozen=True)
class Part:
    """The footprint of every layer: ``slices[k]`` for layer k, the last one past the end."""

    slices: np.ndarray  # (S, n) bool, S ≥ 1

    def footprint(self, layer: int) -> np.ndarray:
        return self.slices[min(layer, len(self.slices) - 1)]

    def covered(self, layers: int, nodes: np.ndarray | slice | None = None) -> np.ndarray:
        """How many of the first ``layers`` layers cover each node (n,), or each of ``nodes``."""
        slices = self.slices if nodes is None else self.slices[:, nodes]
        held = min(layers, len(slices))
        count = slices[:held].sum(axis=0, dtype=np.int64)
        return count + max(0, layers - held) * slices[-1]


def load_part(shape: str, grid: Grid, layers: int, layer_height: float) -> Part:
    """The part a job's ``part.shape`` names, on ``grid``, for ``layers`` layers."""
    path = Path(shape)
    if shape in SHAPES or path.suffix.lower() == ".png":
        return Part(part_mask(shape, grid)[None, :])
    if path.is_dir():
        return Part(_mask_folder(path, grid, layers))
    if path.suffix.lower() == ".stl":
        return Part(slice_stl(path, grid, layers, layer_height))
    raise MaskError(
        f"part.shape: {shape!r} is none of {sorted(SHAPES)}, a PNG mask, a folder of "
        "per-layer PNG masks or an STL file"
    )


def _mask_folder(folder: Path, grid: Grid, layers: int) -> np.ndarray:
    numbered = {}
    for png in folder.glob("*.png"):
        digits = re.findall(r"\d+", png.stem)
        if not digits:
            raise MaskError(f"part.shape: {png} has no layer number in its name")
        numbered[int(digits[-1])] = png
    if not numbered:
        raise MaskError(f"part.shape: folder {folder} holds no PNG masks")
    first = min(numbered)
    missing = [k for k in range(first, first + layers) if k not in numbered]
    if missing:
        raise MaskError(
            f"part.shape: folder {folder} has no mask for layer number {missing[0]} "
            f"(the part has {layers} layers, numbered from {first})"
        )
    return np.stack(
        [load_mask(numbered[first + k], grid.nx, grid.ny).ravel() for k in range(layers)]
    )


def slice_stl(path: Path, grid: Grid, layers: int, layer_height: float) -> np.ndarray:
    """(layers, n) footprints of the STL solid at ``path``, placed as the module says."""
    import trimesh

    if not path.is_file():
        raise MaskError(f"part.shape: no STL file at {path}")
    try:
        mesh = trimesh.load(path, file_type="stl", force="mesh")
    except Exception as err:
        raise MaskError(f"part.shape: {path} is not a readable STL file ({err})") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise MaskError(f"part.shape: {path} holds no triangles: not an STL solid")
    if not mesh.is_watertight:
        raise MaskError(
            f"part.shape: {path} is not watertight (a solid's surface must be closed to "
            "tell inside from outside)"
        )
    low, high = mesh.bounds
    size = high[:2] - low[:2]
    bed = np.array([grid.nx * grid.pitch_x, grid.ny * grid.pitch_y])
    if (size > bed).any():
        raise MaskError(
            f"part.shape: {path} is {size[0]:g} × {size[1]:g} mm across, larger than the "
            f"{bed[0]:g} × {bed[1]:g} mm bed"
        )
    triangles = mesh.triangles - np.array([*(low[:2] + high[:2]) / 2 - bed / 2, low[2]])
    heights = (np.arange(layers) + 0.5) * layer_height
    slices = _inside(triangles, grid, heights)
    if not slices.any():
        raise MaskError(f"part.shape: {path} leaves no node covered once sliced onto the grid")
    return slices


def _inside(triangles: np.ndarray, grid: Grid, heights: np.ndarray) -> np.ndarray:
    """(len(heights), n): the node centre's vertical line is inside the solid at each height.

    Where a vertical line crosses the surface is found triangle by triangle (barycentric
    coordinates of the node centres in the triangle's xy projection); a point is inside
    when an odd number of crossings lie below it.
    """
    ix, iy = grid.coords(np.arange(grid.n))
    # Lines through node centres can run exactly along an edge shared by two triangles
    # (a cone's seams through its axis); nudged off by a generic amount, no line does.
    x = (ix + 0.5 + 1.3e-7) * grid.pitch_x
    y = (iy + 0.5 + 0.7e-7) * grid.pitch_y
    below = np.zeros((heights.size, grid.n), dtype=np.int64)
    for a, b, c in triangles:
        lo, hi = np.minimum(np.minimum(a, b), c), np.maximum(np.maximum(a, b), c)
        near = np.flatnonzero((x >= lo[0]) & (x < hi[0]) & (y >= lo[1]) & (y < hi[1]))
        if near.size == 0:
            continue
        det = (b[1] - c[1]) * (a[0] - c[0]) + (c[0] - b[0]) * (a[1] - c[1])
        if det == 0.0:
            continue  # a vertical triangle: the line grazes it
        px, py = x[near] - c[0], y[near] - c[1]
        wa = ((b[1] - c[1]) * px + (c[0] - b[0]) * py) / det
        wb = ((c[1] - a[1]) * px + (a[0] - c[0]) * py) / det
        wc = 1.0 - wa - wb
        hit = (wa > 0) & (wb > 0) & (wc > 0)
        z = wa[hit] * a[2] + wb[hit] * b[2] + wc[hit] * c[2]
        below[:, near[hit]] += z[None, :] < heights[:, None]
    return below % 2 == 1
