"""Scans from a real scanner's software: read, checked and put on the job's grid.

Three formats (docs/printers.md, "Scan files"):

* ``*.csv`` — the profile export: ``# key: value`` header lines (``format``, ``units``,
  ``pitch_mm``, optionally ``origin_mm`` and ``layer``), then one line per profile (row y)
  of comma-separated heights along x; ``nan`` or an empty field is a dropout;
* ``*.npy`` — a 2-D float array (row y, column x), and
* ``*.tif`` / ``*.tiff`` — a 32-bit float (mode 'F') TIFF,

the last two with a JSON sidecar of the same stem holding ``units``, ``pitch_mm`` and
optionally ``origin_mm``. ``origin_mm`` is where the centre of point (0, 0) lies on the bed
(default: half a scan pitch in, the centre of the first cell, as for the grid's nodes).

Every problem is a :class:`ScanError` that names the file and what is allowed, because a
refused scan is shown to the operator, who fixes the file.
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from inkjet.files import atomic_write
from inkjet.model.grid import Grid, per_axis
from inkjet.plant.scanner import Scanner, fill_dropouts

FORMAT = "inkjet-dmpc scan v1"
UNITS = {"mm": 1.0, "um": 1e-3, "µm": 1e-3}
"""Height units a scan may be in, and one of each in mm."""
SUFFIXES = (".csv", ".npy", ".tif", ".tiff")
ON_GRID_MM = 1e-9
"""Pitches and origins this close to the grid's are the grid's: no resampling."""


class ScanError(ValueError):
    """A file that cannot be used as a scan; the message names it and says why."""


@dataclass(frozen=True)
class Scan:
    """A height map on a regular grid of points: (ny, nx) heights in ``units``, NaN = dropout."""

    z: np.ndarray
    pitch_mm: tuple[float, float]  # (x, y) between points
    units: str = "mm"
    origin_mm: tuple[float, float] | None = None  # centre of point (0, 0); None: half a pitch in
    layer: int | None = None  # the layer the file says it is of, if it says
    run: str | None = None  # the print (``<run>`` of the bridge's files) it says it is of

    @property
    def origin(self) -> tuple[float, float]:
        px, py = self.pitch_mm
        return self.origin_mm if self.origin_mm is not None else (px / 2, py / 2)

    def heights_mm(self) -> np.ndarray:
        return self.z * UNITS[self.units]


def from_grid(heights: np.ndarray, grid: Grid, units: str = "mm") -> Scan:
    """A scan of node heights (mm, by node), one point per node: what the test printer writes."""
    return Scan(grid.to_map(heights) / UNITS[units], (grid.pitch_x, grid.pitch_y), units)


def _meta(where: Path, meta: dict[str, Any], z: np.ndarray) -> Scan:
    """A :class:`Scan` of ``z`` from its header or sidecar, each key checked."""
    units = str(meta.get("units", ""))
    if units not in UNITS:
        raise ScanError(f"{where}: units must be one of {', '.join(UNITS)}, got {units!r}")
    try:
        pitch = per_axis(_numbers(meta["pitch_mm"]))
        origin = per_axis(_numbers(meta["origin_mm"])) if "origin_mm" in meta else None
    except KeyError:
        raise ScanError(f"{where}: pitch_mm is missing (mm between points, x or [x, y])") from None
    except (TypeError, ValueError) as err:
        raise ScanError(
            f"{where}: pitch_mm and origin_mm must be a number or [x, y]: {err}"
        ) from None
    if not all(np.isfinite(p) and p > 0 for p in pitch):
        raise ScanError(f"{where}: pitch_mm must be > 0, got {meta['pitch_mm']!r}")
    if z.ndim != 2 or min(z.shape) < 1:
        raise ScanError(f"{where}: a scan is a 2-D height map, got shape {z.shape}")
    if np.isinf(z).any():
        raise ScanError(f"{where}: infinite heights; a missing point is NaN or an empty field")
    layer = meta.get("layer")
    try:
        layer = None if layer is None else int(layer)
    except (TypeError, ValueError):
        raise ScanError(f"{where}: layer must be a whole number, got {layer!r}") from None
    run = meta.get("run")
    return Scan(z.astype(float), pitch, units, origin, layer, None if run is None else str(run))


def _numbers(value: object) -> float | tuple[float, float]:
    if isinstance(value, str):
        value = [float(v) for v in value.replace(",", " ").split()]
    if isinstance(value, list | tuple):
        if len(value) == 1:
            return float(value[0])
        if len(value) != 2:
            raise ValueError(f"{value!r} has {len(value)} numbers")
        return float(value[0]), float(value[1])
    return float(value)  # type: ignore[arg-type]


def read_csv(path: Path) -> Scan:
    """A profile export: ``# key: value`` header lines, then one profile per line."""
    meta = {}
    try:
        with open(path, encoding="utf-8") as f:
            for line in f:
                if not line.startswith("#"):
                    break
                key, sep, value = line[1:].partition(":")
                if sep:
                    meta[key.strip()] = value.strip()
    except UnicodeDecodeError:
        raise ScanError(f"{path}: not a text file, so not a CSV scan") from None
    if meta.get("format") != FORMAT:
        raise ScanError(f"{path}: not a scan: the header has no '# format: {FORMAT}' line")
    try:
        try:  # the parser reads the file itself: the fast path, with no empty field
            z = np.loadtxt(path, delimiter=",", comments="#", ndmin=2, encoding="utf-8")
        except ValueError:
            text = path.read_text(encoding="utf-8").splitlines()
            body = [line for line in text if line.strip() and not line.startswith("#")]
            z = np.loadtxt(_empty_fields_as_nan(body), delimiter=",", ndmin=2)
    except ValueError as err:
        raise ScanError(f"{path}: not a scan: {err}") from None
    return _meta(path, meta, z)


def _empty_fields_as_nan(rows: list[str]) -> list[str]:
    """An empty field is a dropout: ``nan`` for the parser (leading, inner and trailing)."""
    rows = [row.replace(",,", ",nan,").replace(",,", ",nan,") for row in rows]
    return [
        ("nan" + row if row.startswith(",") else row) + ("nan" if row.endswith(",") else "")
        for row in rows
    ]


def sidecar(path: Path) -> Path:
    return path.with_suffix(".json")


def read_array(path: Path) -> Scan:
    """A ``.npy`` or float TIFF height map with its JSON sidecar."""
    try:
        meta = json.loads(sidecar(path).read_text())
    except FileNotFoundError:
        raise ScanError(f"{path}: its sidecar {sidecar(path).name} is missing") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ScanError(f"{sidecar(path)}: not JSON ({err})") from None
    if not isinstance(meta, dict):
        raise ScanError(f"{sidecar(path)}: must be a JSON object with units and pitch_mm")
    try:
        if path.suffix == ".npy":
            z = np.load(path, allow_pickle=False)
        else:
            with Image.open(path) as image:
                if image.mode != "F":
                    raise ScanError(
                        f"{path}: a TIFF scan must be 32-bit float (mode 'F'), got {image.mode!r}"
                    )
                z = np.asarray(image, dtype=float)
    except (OSError, ValueError) as err:
        if isinstance(err, ScanError):
            raise
        raise ScanError(f"{path}: not a scan: {err}") from None
    if not np.issubdtype(z.dtype, np.floating):
        raise ScanError(f"{path}: heights must be floating point, got {z.dtype}")
    return _meta(path, meta, z)


def read(path: Path) -> Scan:
    """A scan in any of the formats, by its suffix."""
    if path.suffix not in SUFFIXES:
        raise ScanError(f"{path}: not a scan: the suffix must be one of {', '.join(SUFFIXES)}")
    return read_csv(path) if path.suffix == ".csv" else read_array(path)


def write_csv(path: Path, scan: Scan, decimals: int | None = None) -> None:
    """The CSV export, written atomically. By default 17 significant digits, so a height in
    the scan's units reads back as the very same double; ``decimals`` rounds as a scanner's
    export does (e.g. 1 for 0.1 µm). The scan's ``run`` and ``layer`` go in the header."""
    header = [f"format: {FORMAT}", f"units: {scan.units}"]
    header += [f"pitch_mm: {scan.pitch_mm[0]!r}, {scan.pitch_mm[1]!r}"]
    header += [f"origin_mm: {scan.origin[0]!r}, {scan.origin[1]!r}"]
    header += [] if scan.run is None else [f"run: {scan.run}"]
    header += [] if scan.layer is None else [f"layer: {scan.layer}"]
    buffer = io.BytesIO()
    np.savetxt(
        buffer,
        scan.z,
        fmt="%.17g" if decimals is None else f"%.{decimals}f",
        delimiter=",",
        header="\n".join(header),
        comments="# ",
        encoding="utf-8",
    )
    atomic_write(path, lambda f: f.write(buffer.getbuffer()))


def write_array(path: Path, scan: Scan) -> None:
    """A ``.npy`` or float TIFF height map, then its sidecar (each written atomically)."""
    buffer = io.BytesIO()
    if path.suffix == ".npy":
        np.save(buffer, scan.z)
    else:
        Image.fromarray(scan.z.astype(np.float32), mode="F").save(buffer, format="TIFF")
    atomic_write(path, lambda f: f.write(buffer.getbuffer()))
    meta: dict[str, object] = {
        "units": scan.units,
        "pitch_mm": list(scan.pitch_mm),
        "origin_mm": list(scan.origin),
    }
    meta |= {} if scan.run is None else {"run": scan.run}
    meta |= {} if scan.layer is None else {"layer": scan.layer}
    atomic_write(sidecar(path), lambda f: f.write(json.dumps(meta).encode()))


def on_grid(scan: Scan, grid: Grid, max_dropout: float, where: Path | str) -> np.ndarray:
    """Heights (mm, by node): dropouts filled, resampled onto the nodes if the scan's
    points are not the nodes. Refused: too many dropouts, or a scan not covering the bed."""
    z = scan.heights_mm()
    missing = float(np.isnan(z).mean())
    if missing > max_dropout:
        raise ScanError(
            f"{where}: {missing:.1%} of the points are missing (NaN or empty), above "
            f"plant.bridge.max_dropout = {max_dropout:.1%}"
        )
    z = fill_dropouts(z) if missing else z
    (px, py), (ox, oy) = scan.pitch_mm, scan.origin
    gx, gy = (grid.pitch_x, grid.pitch_y)
    same = np.allclose([px, py, ox, oy], [gx, gy, gx / 2, gy / 2], rtol=0, atol=ON_GRID_MM)
    if same and z.shape == (grid.ny, grid.nx):
        return z.ravel()
    if min(z.shape) < 2:
        raise ScanError(f"{where}: wrong shape: {z.shape}; resampling needs 2 × 2 points or more")
    xs, ys = ox + px * np.arange(z.shape[1]), oy + py * np.arange(z.shape[0])
    nodes_x, nodes_y = gx * (np.arange(grid.nx) + 0.5), gy * (np.arange(grid.ny) + 0.5)
    reach = (xs[0] - px / 2, xs[-1] + px / 2, ys[0] - py / 2, ys[-1] + py / 2)
    if (
        nodes_x[0] < reach[0] - ON_GRID_MM
        or nodes_x[-1] > reach[1] + ON_GRID_MM
        or nodes_y[0] < reach[2] - ON_GRID_MM
        or nodes_y[-1] > reach[3] + ON_GRID_MM
    ):
        raise ScanError(
            f"{where}: wrong shape: its {z.shape[0]} × {z.shape[1]} points at "
            f"{px:g} × {py:g} mm cover x {reach[0]:g}…{reach[1]:g}, y {reach[2]:g}…{reach[3]:g} "
            f"mm; the {grid.ny} × {grid.nx} nodes need x {nodes_x[0]:g}…{nodes_x[-1]:g}, "
            f"y {nodes_y[0]:g}…{nodes_y[-1]:g} mm"
        )
    # the surface between the scan's points is the bilinear one the scanner emulation samples
    points = Scanner(Grid(z.shape[1], z.shape[0], px, py))
    return points.true_surface(z.ravel(), nodes_x - (ox - px / 2), nodes_y - (oy - py / 2)).ravel()
