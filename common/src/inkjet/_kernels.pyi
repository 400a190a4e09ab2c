"""Types of ``inkjet._kernels``, the compiled kernels (``common/kernels/src/lib.rs``).

Every function takes its arguments positionally, checks them (numpy arrays of the dtype,
dimensions and layout it needs, TypeError or ValueError naming the argument otherwise),
writes its results into the arrays given for them and returns None. Arrays are float64
unless named as index arrays (int64) or ``kind`` (int8).
"""

from typing import Final

import numpy as np

LANE_WIDTH: Final[int]
"""Lanes a sweep moves as one block (``kernels/src/lanes.rs``)."""

def sweep(
    storage: np.ndarray,
    out: np.ndarray,
    volumes: np.ndarray,
    backward: bool,
    general: bool,
    row0: int,
    rows: int,
    col0: int,
    cols: int,
    radius: int,
    nozzle_x: np.ndarray,
    nozzle_y: np.ndarray,
    commanded: np.ndarray,
    centre_x: np.ndarray,
    centre_y: np.ndarray,
    stencil_of: np.ndarray,
    stencils: np.ndarray,
    weights: np.ndarray,
    kh: np.ndarray,
    kv: np.ndarray,
    kind: np.ndarray,
    corner: np.ndarray,
    /,
) -> None:
    """Forward: storage <- A storage + B volumes. Backward: out += B^T storage, storage <-
    A^T storage."""

def droplet_weights(
    centre_x: np.ndarray,
    centre_y: np.ndarray,
    stencil_of: np.ndarray,
    stencils: np.ndarray,
    factors: np.ndarray,
    nx: int,
    ny: int,
    scale: float,
    out: np.ndarray,
    /,
) -> None:
    """Each step's stencil weight, renormalised on the grid, into out."""

def ascend(prices: np.ndarray, step: float, gradient: np.ndarray, staged: np.ndarray, /) -> None:
    """prices += step * gradient, the new prices also into staged."""

def clipped_stationary_point(
    prices: np.ndarray,
    moved: np.ndarray,
    e_factor: np.ndarray,
    pushed: np.ndarray,
    c_u: np.ndarray,
    u_scale: float,
    lower: float,
    upper: float,
    errors: np.ndarray,
    inputs: np.ndarray,
    previous: np.ndarray,
    /,
) -> None:
    """Algorithm 1 line 6 in closed form."""

def gradient_and_sums(
    errors: np.ndarray,
    predicted: np.ndarray,
    z: np.ndarray,
    prices: np.ndarray,
    rows: np.ndarray,
    starts: np.ndarray,
    previous: np.ndarray,
    step: float,
    first: bool,
    gradient: np.ndarray,
    sums: np.ndarray,
    /,
) -> None:
    """Algorithm 1 line 8 on the own rows and each region's partial sums."""

def scaled_gradient_and_sums(
    errors: np.ndarray,
    predicted: np.ndarray,
    z: np.ndarray,
    prices: np.ndarray,
    inputs: np.ndarray,
    c_u: np.ndarray,
    rows: np.ndarray,
    starts: np.ndarray,
    node: bool,
    curvature: np.ndarray,
    weights: np.ndarray,
    r: float,
    rho: float,
    lower: float,
    upper: float,
    base_gradient: np.ndarray,
    base_direction: np.ndarray,
    base_step: float,
    first: bool,
    gradient: np.ndarray,
    direction: np.ndarray,
    sums: np.ndarray,
    /,
) -> None:
    """Line 8 on the own rows, the scaled step's direction and each region's partial sums."""

def nesterov_gradient_and_sums(
    errors: np.ndarray,
    predicted: np.ndarray,
    z: np.ndarray,
    prices: np.ndarray,
    iterate: np.ndarray,
    scale: np.ndarray,
    rows: np.ndarray,
    starts: np.ndarray,
    direction: np.ndarray,
    sums: np.ndarray,
    /,
) -> None:
    """Line 8 on the own rows, Nesterov's direction and each region's partial sums."""

def extrapolate(
    prices: np.ndarray,
    iterate: np.ndarray,
    direction: np.ndarray,
    step: float,
    momentum: float,
    staged: np.ndarray,
    /,
) -> None:
    """Nesterov's update: prices and iterate moved, the new prices also into staged."""

def column_sums(rows: np.ndarray, total: np.ndarray, /) -> None:
    """Column sums of rows, added row after row, into total."""

def put_rows(
    source: np.ndarray, picks: np.ndarray, target: np.ndarray, positions: np.ndarray, /
) -> None:
    """target[positions] = source[picks], row by row."""

def take_rows(source: np.ndarray, rows: np.ndarray, out: np.ndarray, /) -> None:
    """out = source[rows], row by row."""

def diffuse(pattern: np.ndarray, levels: np.ndarray, path: np.ndarray, out: np.ndarray, /) -> None:
    """pattern on the drop levels by error diffusion along path, into out."""
