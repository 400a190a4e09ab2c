"""The droplet library: the set of droplet shapes and volumes the printer draws from (paper §V).

The paper's plant picks, for every deposition, a random droplet out of 167 measured samples;
the controller's model uses their average shape. A library holds M droplet *stencils*
(M, S, S) of volume fractions on the grid's nodes, each summing to one, and their volumes as
*volume factors* relative to the nominal volume. On a grid with a pitch per axis a round
droplet covers more nodes along the finer axis.

A library is either synthetic (Gaussian spots with random width and volume, see
:meth:`DropletLibrary.synthetic`) or loaded from a user's measurements, an ``.npz`` file with

* ``heights`` — float array (M, H, W): measured height profile (mm) of each single droplet on
  a flat substrate, baseline removed, all values ≥ 0;
* ``pitch_mm`` — scalar: the sampling pitch (mm) of the profiles, the same along x and y.

Other keys are ignored. See ``docs/droplets-and-scanner.md``.
"""

from __future__ import annotations

import warnings
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, ValidationInfo, field_validator

from inkjet.model.droplet import PICOLITRE_MM3, gaussian_stencil
from inkjet.model.grid import PitchMM, nodes_per_mean_pitch, per_axis

MIN_FACTOR = 1e-3
"""Floor for drawn volume factors and width factors, so that "clipped positive" stays > 0."""

CROP_WARNING = 0.05
"""Warn when the stencil crops more than this fraction of a measured droplet's volume."""

REQUIRED_KEYS = ("heights", "pitch_mm")


class DropletLibraryError(ValueError):
    """A droplet library file or library array that cannot be used, with the reason."""


class DropletLibraryConfig(BaseModel):
    """Where the droplet library comes from and, for a synthetic one, its statistics."""

    model_config = ConfigDict(extra="forbid")

    source: Literal["synthetic"] | Path = "synthetic"
    count: int = 167
    volume_sigma: float = 0.10
    width_sigma: float = 0.10
    nominal_width: float = 0.45
    stencil_radius: int = 2
    placement_sigma: float = 0.25

    @field_validator("count")
    @classmethod
    def _count(cls, v: int) -> int:
        if v < 1:
            raise ValueError(f"count must be ≥ 1 (number of droplets in the library), got {v}")
        return v

    @field_validator("volume_sigma", "width_sigma", "placement_sigma")
    @classmethod
    def _sigma(cls, v: float, info: ValidationInfo) -> float:
        if not 0.0 <= v < 1.0:
            raise ValueError(f"{info.field_name} must be ≥ 0 and < 1, got {v}")
        return v

    @field_validator("nominal_width")
    @classmethod
    def _width(cls, v: float) -> float:
        if not 0.0 < v <= 5.0:
            raise ValueError(
                f"nominal_width (Gaussian σ in mean pitches) must be > 0 and ≤ 5, got {v}"
            )
        return v

    @field_validator("stencil_radius")
    @classmethod
    def _radius(cls, v: int) -> int:
        if not 0 <= v <= 10:
            raise ValueError(f"stencil_radius must be between 0 and 10 nodes, got {v}")
        return v


@dataclass(frozen=True)
class DropletLibrary:
    """M droplet stencils (M, S, S) of volume fractions and their volume factors (M,).

    ``widths`` (Gaussian σ in mean pitches √(p_x p_y)) is set for synthetic libraries, so
    sub-pitch shifts can re-evaluate the Gaussian exactly; measured libraries are shifted by
    interpolation. ``width_nodes`` is how many nodes one mean pitch spans along x and y
    (:func:`inkjet.model.grid.nodes_per_mean_pitch`), 1 and 1 on a square grid.
    ``pitch_mm`` and ``nominal_volume_pl`` give the physical scale when known (a loaded
    library knows both: the grid pitch and its mean measured volume).
    """

    stencils: np.ndarray
    volume_factors: np.ndarray
    widths: np.ndarray | None = None
    pitch_mm: PitchMM | None = None
    nominal_volume_pl: float | None = None
    width_nodes: tuple[float, float] = (1.0, 1.0)

    def __post_init__(self) -> None:
        s, v = self.stencils, self.volume_factors
        if s.ndim != 3 or s.shape[1] != s.shape[2] or s.shape[1] % 2 != 1:
            raise DropletLibraryError(f"stencils must be (M, S, S) with S odd, got {s.shape}")
        if v.shape != (s.shape[0],) or s.shape[0] < 1:
            raise DropletLibraryError(
                f"need one volume factor per stencil (M ≥ 1), got {v.shape} for {s.shape}"
            )
        if np.any(~np.isfinite(v)) or np.any(v <= 0):
            raise DropletLibraryError("volume factors must be finite and > 0")
        if not np.allclose(s.sum(axis=(1, 2)), 1.0, atol=1e-9) or np.any(s < 0):
            raise DropletLibraryError("every stencil must be non-negative and sum to 1")
        if self.widths is not None and self.widths.shape != v.shape:
            raise DropletLibraryError(f"widths must have shape {v.shape}, got {self.widths.shape}")

    @property
    def count(self) -> int:
        return self.stencils.shape[0]

    @property
    def radius(self) -> int:
        return self.stencils.shape[1] // 2

    # --- construction -----------------------------------------------------------------------

    @classmethod
    def synthetic(
        cls, config: DropletLibraryConfig, rng: np.random.Generator, grid_pitch: PitchMM = 1.0
    ) -> DropletLibrary:
        """Gaussian droplets with volume ~ N(1, volume_sigma) and width ~ nominal·N(1, width_sigma).

        Both are clipped to stay positive. The factors are kept as drawn (mean 1 in
        expectation, not rescaled), so a finite library carries a small volume bias, as a
        measured one would relative to the controller's nominal volume. Widths are in mean
        pitches of ``grid_pitch`` (one pitch or (x, y), mm): the spots are round in mm.
        """
        m = config.count
        factors = np.clip(rng.normal(1.0, config.volume_sigma, m), MIN_FACTOR, None)
        widths = config.nominal_width * np.clip(
            rng.normal(1.0, config.width_sigma, m), MIN_FACTOR, None
        )
        across, down = nodes_per_mean_pitch(grid_pitch)
        stencils = np.stack(
            [gaussian_stencil((w * across, w * down), config.stencil_radius) for w in widths]
        )
        return cls(
            stencils=stencils,
            volume_factors=factors,
            widths=widths,
            width_nodes=(across, down),
        )

    @classmethod
    def from_config(
        cls, config: DropletLibraryConfig, grid_pitch: PitchMM, rng: np.random.Generator
    ) -> DropletLibrary:
        """The library ``config.source`` names: synthetic (drawn from ``rng``) or a file.

        ``grid_pitch`` (mm) is one pitch or (x, y).
        """
        if config.source == "synthetic":
            return cls.synthetic(config, rng, grid_pitch)
        return cls.load(config.source, grid_pitch, config.stencil_radius)

    @classmethod
    def load(cls, path: str | Path, grid_pitch: PitchMM, stencil_radius: int = 2) -> DropletLibrary:
        """Read measured droplets (``heights``, ``pitch_mm``) and resample them onto the grid.

        Volume = Σ heights · pitch² (mm³). Each profile is integrated onto grid cells of size
        ``grid_pitch`` (one pitch or (x, y), mm) centred on the profile's centroid, which
        conserves volume, and cropped to the (2r+1)² stencil. Volume factors are volumes
        over their mean.
        """
        if min(per_axis(grid_pitch)) <= 0:
            raise DropletLibraryError(f"grid_pitch must be > 0 mm, got {grid_pitch}")
        if stencil_radius < 0:
            raise DropletLibraryError(f"stencil_radius must be ≥ 0, got {stencil_radius}")
        heights, pitch = _read_npz(Path(path))
        volumes = heights.sum(axis=(1, 2)) * pitch * pitch
        stencils = _resample(heights, pitch, per_axis(grid_pitch), stencil_radius)
        kept = stencils.sum(axis=(1, 2))  # fraction of each volume inside the stencil
        if kept.min() < 1.0 - CROP_WARNING:
            worst = int(np.argmin(kept))
            warnings.warn(
                f"{path}: stencil_radius={stencil_radius} keeps only {kept[worst]:.1%} of "
                f"droplet {worst}'s volume; consider a larger stencil_radius",
                stacklevel=2,
            )
        stencils /= stencils.sum(axis=(1, 2), keepdims=True)
        return cls(
            stencils=stencils,
            volume_factors=volumes / volumes.mean(),
            pitch_mm=grid_pitch,
            nominal_volume_pl=float(volumes.mean() / PICOLITRE_MM3),
        )

    def save(
        self,
        path: str | Path,
        pitch_mm: float | None = None,
        nominal_volume_pl: float | None = None,
    ) -> None:
        """Write the library in the measured-library format (heights in mm, ``pitch_mm``).

        Heights = stencil · volume factor · nominal volume / pitch². The scale defaults to the
        library's own ``pitch_mm`` / ``nominal_volume_pl``; a synthetic library needs both.
        The format samples x and y at one pitch, so a library on a grid with a pitch per
        axis is saved only with an explicit ``pitch_mm``.
        """
        pitch = pitch_mm if pitch_mm is not None else self.pitch_mm
        volume = nominal_volume_pl if nominal_volume_pl is not None else self.nominal_volume_pl
        if pitch is None or volume is None:
            raise DropletLibraryError(
                "saving needs the physical scale: pass pitch_mm and nominal_volume_pl "
                "(a synthetic library has neither)"
            )
        if isinstance(pitch, tuple):
            raise DropletLibraryError(
                f"the library file samples x and y at one pitch_mm; this library is on a "
                f"{pitch[0]:g} × {pitch[1]:g} mm grid: pass the pitch_mm to save it at"
            )
        if pitch <= 0 or volume <= 0:
            raise DropletLibraryError(
                f"pitch_mm and nominal_volume_pl must be > 0, got {pitch} and {volume}"
            )
        scale = volume * PICOLITRE_MM3 / (pitch * pitch)
        heights = self.stencils * (self.volume_factors * scale)[:, None, None]
        with open(path, "wb") as f:  # a file object: np.savez would otherwise append ".npz"
            np.savez_compressed(f, heights=heights, pitch_mm=np.float64(pitch))

    # --- use ------------------------------------------------------------------------------------

    def mean_stencil(self) -> np.ndarray:
        """Volume-weighted mean droplet shape, summing to 1: the controller's model droplet."""
        w = self.volume_factors / self.volume_factors.sum()
        mean = np.tensordot(w, self.stencils, axes=1)
        return mean / mean.sum()

    def mean_volume_factor(self) -> float:
        return float(self.volume_factors.mean())

    def shifted_stencils(self, droplets: np.ndarray, shifts: np.ndarray) -> np.ndarray:
        """Stencils of library droplets ``droplets`` (m,) moved by sub-pitch ``shifts`` (m, 2).

        ``shifts`` are (x, y) in pitches, within [−0.5, 0.5]. Synthetic droplets are
        re-evaluated as shifted Gaussians, (m, S, S); measured ones are shifted by bilinear
        interpolation on a stencil padded by one node, (m, S+2, S+2), which keeps all mass.
        """
        droplets = np.asarray(droplets, dtype=np.int64)
        shifts = np.asarray(shifts, dtype=float).reshape(droplets.size, 2)
        if np.any(np.abs(shifts) > 0.5 + 1e-12):
            raise ValueError("sub-pitch shifts must lie within [-0.5, 0.5] pitches")
        if self.widths is not None:
            across, down = self.width_nodes
            widths = self.widths[droplets]
            return _gaussian_stencils(widths * across, widths * down, self.radius, shifts)
        return _bilinear_shift(self.stencils[droplets], shifts)


# --- helpers ------------------------------------------------------------------------------------


def _gaussian_stencils(
    widths_x: np.ndarray, widths_y: np.ndarray, radius: int, shifts: np.ndarray
) -> np.ndarray:
    """Vectorised :func:`gaussian_stencil`: one (2r+1)² stencil per width (x, y, in nodes) and
    (x, y) shift."""
    from scipy import special

    edges = np.arange(-radius, radius + 2) - 0.5

    def cell_mass(shift: np.ndarray, widths: np.ndarray) -> np.ndarray:
        cdf = 0.5 * (
            1.0 + special.erf((edges[None, :] - shift[:, None]) / (np.sqrt(2.0) * widths[:, None]))
        )
        return np.diff(cdf, axis=1)

    out = (
        cell_mass(shifts[:, 1], widths_y)[:, :, None]
        * cell_mass(shifts[:, 0], widths_x)[:, None, :]
    )
    return out / out.sum(axis=(1, 2), keepdims=True)


def _bilinear_shift(stencils: np.ndarray, shifts: np.ndarray) -> np.ndarray:
    """Move each stencil by (fx, fy), |f| ≤ ½, splitting every cell's mass over two cells."""
    padded = np.pad(stencils, ((0, 0), (1, 1), (1, 1)))
    for axis, f in ((2, shifts[:, 0]), (1, shifts[:, 1])):
        frac = np.abs(f)[:, None, None]
        moved = np.where(
            (f > 0)[:, None, None], np.roll(padded, 1, axis=axis), np.roll(padded, -1, axis=axis)
        )
        padded = (1.0 - frac) * padded + frac * moved
    return padded


def _read_npz(path: Path) -> tuple[np.ndarray, float]:
    """Load and validate ``heights`` (M, H, W) and ``pitch_mm`` from a library file."""
    if not path.is_file():
        raise DropletLibraryError(f"droplet library file not found: {path}")
    try:
        data = np.load(path, allow_pickle=False)
        if not isinstance(data, np.lib.npyio.NpzFile):
            raise DropletLibraryError(
                f"{path} holds a single array; a droplet library is an .npz with keys "
                f"{list(REQUIRED_KEYS)}"
            )
        with data:
            missing = [k for k in REQUIRED_KEYS if k not in data.files]
            if missing:
                raise DropletLibraryError(
                    f"{path} is missing key(s) {missing}; found {sorted(data.files)}, "
                    f"need {list(REQUIRED_KEYS)}"
                )
            heights, pitch = data["heights"], data["pitch_mm"]
    except DropletLibraryError:
        raise
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error) as err:
        raise DropletLibraryError(
            f"cannot read droplet library {path}: not a valid .npz file ({err})"
        ) from None
    return _check_heights(path, heights), _check_pitch(path, pitch)


def _check_heights(path: Path, heights: np.ndarray) -> np.ndarray:
    if heights.dtype.kind not in "biuf":
        raise DropletLibraryError(f"{path}: heights must be numeric, got dtype {heights.dtype}")
    if heights.ndim != 3:
        hint = " (for a single droplet use heights[None])" if heights.ndim == 2 else ""
        raise DropletLibraryError(
            f"{path}: heights must be 3-D (M droplets, H, W), got shape {heights.shape}{hint}"
        )
    if heights.size == 0:
        raise DropletLibraryError(f"{path}: heights is empty, shape {heights.shape}")
    heights = heights.astype(float)
    bad = ~np.isfinite(heights).all(axis=(1, 2))
    if bad.any():
        raise DropletLibraryError(
            f"{path}: heights contain NaN or infinite values in droplet(s) {_first(bad)}"
        )
    negative = np.asarray((heights < 0).any(axis=(1, 2)))
    if negative.any():
        raise DropletLibraryError(
            f"{path}: heights must be ≥ 0 mm (min {heights.min():g} mm, droplet(s) "
            f"{_first(negative)}); subtract the substrate baseline and clip noise at 0"
        )
    empty = heights.sum(axis=(1, 2)) <= 0
    if empty.any():
        raise DropletLibraryError(f"{path}: droplet profile(s) {_first(empty)} are all zero")
    return heights


def _check_pitch(path: Path, pitch: np.ndarray) -> float:
    if pitch.size != 1 or pitch.dtype.kind not in "biuf":
        raise DropletLibraryError(
            f"{path}: pitch_mm must be a single number, got shape {pitch.shape} dtype {pitch.dtype}"
        )
    value = float(pitch.reshape(()))
    if not np.isfinite(value) or value <= 0:
        raise DropletLibraryError(f"{path}: pitch_mm must be a finite number > 0, got {value}")
    return value


def _first(mask: np.ndarray, limit: int = 5) -> str:
    """The first few indices where ``mask`` holds, for error messages."""
    idx = np.flatnonzero(mask)
    text = ", ".join(str(i) for i in idx[:limit])
    return text + (f", … ({idx.size} in all)" if idx.size > limit else "")


def _overlap(
    centres: np.ndarray, grid_pitch: float, radius: int, n: int, pitch: float
) -> np.ndarray:
    """(M, 2r+1, n): fraction of source sample c lying in target cell j around each centre."""
    j = np.arange(-radius, radius + 1)
    lo_t = centres[:, None] + (j - 0.5) * grid_pitch
    hi_t = lo_t + grid_pitch
    lo_s = (np.arange(n) - 0.5) * pitch
    hi_s = lo_s + pitch
    length = np.minimum(hi_t[:, :, None], hi_s[None, None, :]) - np.maximum(
        lo_t[:, :, None], lo_s[None, None, :]
    )
    return np.clip(length, 0.0, None) / pitch


def _resample(
    heights: np.ndarray, pitch: float, grid_pitch: tuple[float, float], radius: int
) -> np.ndarray:
    """Integrate each profile onto the grid cells of the stencil, centred on its centroid.

    Samples are treated as uniform cells of side ``pitch``, target cells as ``grid_pitch``
    (x, y); the result is each target cell's share of the volume (not yet renormalised, so
    cropping shows as a sum below 1).
    """
    _, h, w = heights.shape
    total = heights.sum(axis=(1, 2))
    cx = (heights.sum(axis=1) @ np.arange(w)) / total * pitch
    cy = (heights.sum(axis=2) @ np.arange(h)) / total * pitch
    wx = _overlap(cx, grid_pitch[0], radius, w, pitch)
    wy = _overlap(cy, grid_pitch[1], radius, h, pitch)
    return np.einsum("mjr,mrc,mkc->mjk", wy, heights, wx) / total[:, None, None]
