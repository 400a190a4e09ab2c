"""Matrix-free layer operators: 𝒜, ℬ and their transposes applied by running the step model.

A *forward sweep* runs eq. (3) along the printing path, ``h ← A_k h + B_k u_k`` for every
step k, so one sweep computes ``𝒜 h + ℬ u`` exactly (eq. 6) with nothing stored but the
heights. A_k = I − D K_k Dᵀ is symmetric, so the *adjoint sweep* runs the path backwards:
at step k it first reads ``(ℬᵀ λ)_k = B_kᵀ μ`` and then moves ``μ ← A_k μ``; at the end
``μ = 𝒜ᵀ λ``. Several right-hand sides (*lanes*, e.g. the N horizon steps) share one sweep.

A sweep may cover a *tile* of the grid only (:class:`inkjet.tiles.Tile`, a rectangle): the
steps whose nozzle lies in the tile, with every link that leaves the tile closed and every
droplet share that lands outside it dropped. A tile's nodes then equal the whole grid's up
to what crosses its edges, which decays geometrically with the distance (see
:mod:`inkjet.halo`); the tile of the whole grid is exact.

The kernels are compiled by numba, release the GIL and are cached on disk.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numba
import numpy as np

from inkjet.tiles import Tile

_JIT = {"cache": True, "nogil": True, "error_model": "numpy"}


LANE_WIDTH = 5
"""Lanes a sweep moves as one block: the default horizon N = 5, so its lanes need no padding.

A compile-time constant, so every lane loop of the kernels has a fixed trip count and
compiles to straight code with no run-time lane loop or alias checks; other lane counts
run in blocks, the last one padded (a padding lane stays zero: 𝒜 0 = 0, no droplet lands
in it). The sweeps run in storage of whole blocks (see :func:`lane_storage`).
"""


@numba.njit(**_JIT)
def _flow(state, flux, lane0, x0, x1, y0, y1, row0, col0, cols, blocks, kh, kv):  # pragma: no cover
    """One block ← A_k block on the window [x0, x1] × [y0, y1] (global nodes, tile storage).

    ``state`` is the tile's storage flattened, ``lane0`` the block's first lane: tile node
    a's lane l of the block is ``state[(a * blocks + lane0 // W) * W + l]``.
    """
    width = LANE_WIDTH
    block = lane0 // width
    m = 0
    for y in range(y0, y1 + 1):
        base = (y - row0) * cols - col0
        for x in range(x0, x1):
            a = ((base + x) * blocks + block) * width
            b = a + blocks * width
            k = kh[y - row0, x - col0]
            for lane in range(width):
                flux[m, lane] = k * (state[a + lane] - state[b + lane])
            m += 1
    for y in range(y0, y1):
        base = (y - row0) * cols - col0
        for x in range(x0, x1 + 1):
            a = ((base + x) * blocks + block) * width
            b = a + cols * blocks * width
            k = kv[y - row0, x - col0]
            for lane in range(width):
                flux[m, lane] = k * (state[a + lane] - state[b + lane])
            m += 1
    m = 0
    for y in range(y0, y1 + 1):
        base = (y - row0) * cols - col0
        for x in range(x0, x1):
            a = ((base + x) * blocks + block) * width
            b = a + blocks * width
            for lane in range(width):
                state[a + lane] -= flux[m, lane]
                state[b + lane] += flux[m, lane]
            m += 1
    for y in range(y0, y1):
        base = (y - row0) * cols - col0
        for x in range(x0, x1 + 1):
            a = ((base + x) * blocks + block) * width
            b = a + cols * blocks * width
            for lane in range(width):
                state[a + lane] -= flux[m, lane]
                state[b + lane] += flux[m, lane]
            m += 1


@numba.njit(**_JIT)
def _flow_3x3(state, lane0, r, x0, cols, blocks, kh, kv):  # pragma: no cover - compiled
    """One block ← A_k block on an interior 3 × 3 window (flow radius 1), unrolled.

    ``r`` and ``x0`` are the window's first row and column in the tile, ``cols`` the tile's
    width; the same sums in the same order as :func:`_flow`, so either gives the same bits.
    """
    width = LANE_WIDTH
    step = blocks * width
    a0 = ((r * cols + x0) * blocks + lane0 // width) * width
    a1, a2 = a0 + cols * step, a0 + 2 * cols * step
    h00, h01 = kh[r, x0], kh[r, x0 + 1]
    h10, h11 = kh[r + 1, x0], kh[r + 1, x0 + 1]
    h20, h21 = kh[r + 2, x0], kh[r + 2, x0 + 1]
    v00, v01, v02 = kv[r, x0], kv[r, x0 + 1], kv[r, x0 + 2]
    v10, v11, v12 = kv[r + 1, x0], kv[r + 1, x0 + 1], kv[r + 1, x0 + 2]
    for lane in range(width):
        i0, i1, i2 = a0 + lane, a1 + lane, a2 + lane
        s00, s01, s02 = state[i0], state[i0 + step], state[i0 + 2 * step]
        s10, s11, s12 = state[i1], state[i1 + step], state[i1 + 2 * step]
        s20, s21, s22 = state[i2], state[i2 + step], state[i2 + 2 * step]
        f0, f1 = h00 * (s00 - s01), h01 * (s01 - s02)
        f2, f3 = h10 * (s10 - s11), h11 * (s11 - s12)
        f4, f5 = h20 * (s20 - s21), h21 * (s21 - s22)
        g0, g1, g2 = v00 * (s00 - s10), v01 * (s01 - s11), v02 * (s02 - s12)
        g3, g4, g5 = v10 * (s10 - s20), v11 * (s11 - s21), v12 * (s12 - s22)
        state[i0] = s00 - f0 - g0
        state[i0 + step] = s01 + f0 - f1 - g1
        state[i0 + 2 * step] = s02 + f1 - g2
        state[i1] = s10 - f2 + g0 - g3
        state[i1 + step] = s11 + f2 - f3 + g1 - g4
        state[i1 + 2 * step] = s12 + f3 + g2 - g5
        state[i2] = s20 - f4 + g3
        state[i2 + step] = s21 + f4 - f5 + g4
        state[i2 + 2 * step] = s22 + f5 + g5


@numba.njit(**_JIT)
def _droplet_weights(
    centre_x, centre_y, stencil_of, stencils, factors, nx, ny, scale
):  # pragma: no cover
    """Height units per volume unit of each step's stencil, renormalised on the grid.

    Near the grid's edge a stencil is cut and renormalised, so every droplet keeps all of
    its volume on the grid (the column sums of ℬ equal the droplet volume).
    """
    weights = np.empty(centre_x.size)
    half = stencils.shape[1] // 2
    for k in range(centre_x.size):
        stencil = stencils[stencil_of[k]]
        total = 0.0
        for dy in range(stencil.shape[0]):
            y = centre_y[k] + dy - half
            if 0 <= y < ny:
                for dx in range(stencil.shape[1]):
                    x = centre_x[k] + dx - half
                    if 0 <= x < nx:
                        total += stencil[dy, dx]
        weights[k] = scale * factors[k] / total
    return weights


@numba.njit(inline="always", **_JIT)
def _droplet(
    state, buffer, backward, whole, stencil, px, py, row0, row1, col0, col1, blocks, block
):  # fmt: skip  # pragma: no cover - compiled
    """Forward: state += stencil ⊗ buffer (B_k u_k). Backward: buffer += stencilᵀ state (B_kᵀ μ).

    ``whole``: the stencil lies in the tile (rows row0 … row1, columns col0 … col1), so
    nothing is checked; else the shares landing outside it are dropped.
    """
    width = LANE_WIDTH
    size = stencil.shape[0]
    half = size // 2
    for dy in range(size):
        y = py + dy - half
        if whole or row0 <= y <= row1:
            for dx in range(size):
                x = px + dx - half
                if whole or col0 <= x <= col1:
                    w = stencil[dy, dx]
                    a = (((y - row0) * (col1 - col0 + 1) + x - col0) * blocks + block) * width
                    if backward:
                        for lane in range(width):
                            buffer[lane] += w * state[a + lane]
                    else:
                        for lane in range(width):
                            state[a + lane] += w * buffer[lane]


@numba.njit(**_JIT)
def _sweep(
    storage, out, volumes, backward, general, row0, rows, col0, cols, radius, nozzle_x,
    nozzle_y, commanded, centre_x, centre_y, stencil_of, stencils, weights, kh, kv,
):  # fmt: skip  # pragma: no cover - compiled
    """Forward: state ← 𝒜 state + ℬ volumes. Backward: out += ℬᵀ state, then state ← 𝒜ᵀ state.

    The state is the first ``out.shape[1]`` (backward) or ``volumes.shape[1]`` (forward)
    lanes of ``storage`` (tile nodes, blocks × LANE_WIDTH). One body for both directions
    keeps them each other's exact transpose. ``general`` sends every step down the general
    path (bounds checked, windowed flow), which the fast path must match bit for bit.
    """
    width = LANE_WIDTH
    blocks = storage.shape[1] // width
    lanes = out.shape[1] if backward else volumes.shape[1]
    state = storage.reshape(storage.size)
    flux = np.empty((2 * (2 * radius + 1) * (2 * radius) + 1, width))
    buffer = np.zeros(width)
    row1, col1 = row0 + rows - 1, col0 + cols - 1
    size = stencils.shape[1]
    half = size // 2
    steps = nozzle_x.size
    for lane0 in range(0, lanes, width):
        used = min(width, lanes - lane0)  # the block's lanes that hold a right-hand side
        block = lane0 // width
        for i in range(steps):
            k = steps - 1 - i if backward else i
            st, px, py = stencil_of[k], centre_x[k], centre_y[k]
            whole = col0 + half <= px <= col1 - half and row0 + half <= py <= row1 - half
            whole = whole and not general
            if backward:  # (ℬᵀ μ)_k = B_kᵀ μ before A_k acts
                buffer[:] = 0.0
                _droplet(
                    state, buffer, True, whole, stencils[st], px, py, row0, row1, col0, col1,
                    blocks, block,
                )  # fmt: skip
                for lane in range(used):
                    out[commanded[k], lane0 + lane] += weights[k] * buffer[lane]
            cx, cy = nozzle_x[k], nozzle_y[k]
            x0, x1 = max(cx - radius, col0), min(cx + radius, col1)
            y0, y1 = max(cy - radius, row0), min(cy + radius, row1)
            if radius == 1 and x1 - x0 == 2 and y1 - y0 == 2 and not general:
                _flow_3x3(state, lane0, y0 - row0, x0 - col0, cols, blocks, kh, kv)
            else:
                _flow(state, flux, lane0, x0, x1, y0, y1, row0, col0, cols, blocks, kh, kv)
            if not backward:  # h ← A_k h + B_k u_k
                for lane in range(width):  # a padding lane gets no droplet
                    v = volumes[commanded[k], lane0 + lane] if lane < used else 0.0
                    buffer[lane] = weights[k] * v
                _droplet(
                    state, buffer, False, whole, stencils[st], px, py, row0, row1, col0, col1,
                    blocks, block,
                )  # fmt: skip


@dataclass(frozen=True)
class Droplets:
    """The droplet fired at each step: its stencil, where it lands, its volume factor.

    ``stencils`` is (m, S, S), ``stencil_of`` picks one per step; ``centres`` are global
    node indices (the nozzle's node, or where a placement error moved the droplet).
    """

    stencils: np.ndarray
    stencil_of: np.ndarray
    centres: np.ndarray
    factors: np.ndarray

    @classmethod
    def uniform(cls, stencil: np.ndarray, path: np.ndarray, factor: float = 1.0) -> Droplets:
        """One stencil for every step, centred on the nozzle (the controller's model)."""
        steps = np.asarray(path).size
        return cls(
            np.ascontiguousarray(stencil, dtype=float)[None],
            np.zeros(steps, dtype=np.int64),
            np.asarray(path, dtype=np.int64),
            np.full(steps, float(factor)),
        )


class Sweep:
    """𝒜, ℬ and their transposes on one tile, by sweeps of the step model.

    ``flowability`` is K, a scalar or one value per link of the whole grid; ``scale``
    turns the droplets' volume units into the state's height units (mm per pL by default).
    """

    def __init__(
        self,
        tile: Tile,
        path: np.ndarray,
        flowability: float | np.ndarray,
        flow_radius: int,
        droplets: Droplets,
        scale: float,
    ) -> None:
        grid = tile.grid
        self.tile, self.radius, self.scale = tile, int(flow_radius), float(scale)
        path = np.asarray(path, dtype=np.int64)
        steps = np.flatnonzero(tile.contains(path))  # in path order
        nodes = path[steps]
        self.nozzle_x, self.nozzle_y = (np.ascontiguousarray(c) for c in grid.coords(nodes))
        self.commanded = tile.local(nodes)
        centres = droplets.centres[steps]
        self.centre_x, self.centre_y = (np.ascontiguousarray(c) for c in grid.coords(centres))
        self.stencil_of = np.ascontiguousarray(droplets.stencil_of[steps])
        self.stencils = np.ascontiguousarray(droplets.stencils, dtype=float)
        self.weights = _droplet_weights(
            self.centre_x, self.centre_y, self.stencil_of, self.stencils,
            np.ascontiguousarray(droplets.factors[steps], dtype=float), grid.nx, grid.ny,
            self.scale,
        )  # fmt: skip
        self.kh, self.kv = _tile_links(tile, flowability)

    def _args(self) -> tuple:
        t = self.tile
        return (
            t.row0, t.rows, t.col0, t.cols, self.radius, self.nozzle_x, self.nozzle_y,
            self.commanded, self.centre_x, self.centre_y, self.stencil_of, self.stencils,
            self.weights, self.kh, self.kv,
        )  # fmt: skip

    def forward(
        self,
        heights: np.ndarray,
        volumes: np.ndarray,
        overwrite: bool = False,
        general: bool = False,
    ) -> np.ndarray:
        """𝒜 h + ℬ u for lanes stacked as columns: (tile nodes, lanes) each.

        ``overwrite`` lets the sweep run in ``heights`` itself: without a copy if they are
        :func:`lane_storage`, else copied in and back. ``general``: the general path only.
        """
        volumes = np.asarray(volumes, dtype=float)
        return self._run(
            heights, overwrite, lambda s: _sweep(s, s[:0], volumes, False, general, *self._args())
        )

    def adjoint(
        self,
        prices: np.ndarray,
        overwrite: bool = False,
        out: np.ndarray | None = None,
        general: bool = False,
    ) -> tuple[np.ndarray, np.ndarray]:
        """(𝒜ᵀ λ, ℬᵀ λ) for lanes stacked as columns.

        ``overwrite`` lets the sweep run in ``prices`` itself (as :meth:`forward`);
        ``out`` (tile nodes, lanes) receives ℬᵀ λ instead of a new array.
        """
        lanes = prices.shape[1]
        if out is None:
            out = np.zeros((self.tile.n, lanes))
        else:
            out.fill(0.0)
        swept = self._run(
            prices, overwrite, lambda s: _sweep(s, out, s[:0, :lanes], True, general, *self._args())
        )
        return swept, out

    @staticmethod
    def _run(
        lanes: np.ndarray, overwrite: bool, sweep_in: Callable[[np.ndarray], None]
    ) -> np.ndarray:
        """Run ``sweep_in`` on padded storage holding ``lanes`` (tile nodes, m); the result.

        With ``overwrite`` the result is ``lanes`` (no copy if they are lane storage).
        """
        storage = _storage_of(lanes) if overwrite else None
        if storage is not None:
            sweep_in(storage)
            return lanes
        storage = lane_storage(*np.shape(lanes))
        storage[:] = lanes
        sweep_in(storage.base)
        if overwrite:
            lanes[...] = storage
            return lanes
        return storage


def lane_storage(nodes: int, lanes: int) -> np.ndarray:
    """Zeroed (nodes, lanes) float64 lanes that a sweep with ``overwrite`` runs in directly.

    They are the first ``lanes`` columns of rows padded to whole blocks of LANE_WIDTH.
    """
    width = -(-lanes // LANE_WIDTH) * LANE_WIDTH
    return np.zeros((nodes, width))[:, :lanes]


def _storage_of(lanes: np.ndarray) -> np.ndarray | None:
    """The padded storage whose first columns ``lanes`` are, if it is :func:`lane_storage`."""
    base = lanes.base if isinstance(lanes, np.ndarray) else None
    if (
        base is None
        or base.ndim != 2
        or lanes.ndim != 2
        or base.dtype != np.float64
        or not base.flags.c_contiguous
        or base.shape[1] % LANE_WIDTH
        or base.shape[0] != lanes.shape[0]
        or base.shape[1] - lanes.shape[1] >= LANE_WIDTH
        or lanes.strides != base.strides
        or lanes.ctypes.data != base.ctypes.data
    ):
        return None
    return base


def _tile_links(tile: Tile, flowability: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """K of the tile's horizontal (rows, cols−1) and vertical (rows−1, cols) links."""
    g = tile.grid
    k = np.broadcast_to(np.asarray(flowability, dtype=float), (g.n_links,))
    horizontal = k[: g.n_horizontal_links].reshape(g.ny, g.nx - 1)
    vertical = k[g.n_horizontal_links :].reshape(g.ny - 1, g.nx)
    rows, cols = slice(tile.row0, tile.row0 + tile.rows), slice(tile.col0, tile.col0 + tile.cols)
    return (
        np.ascontiguousarray(horizontal[rows, tile.col0 : tile.col0 + tile.cols - 1]),
        np.ascontiguousarray(vertical[tile.row0 : tile.row0 + tile.rows - 1, cols]),
    )
