"""Matrix-free layer operators: 𝒜, ℬ and their transposes applied by running the step model.

A *forward sweep* runs eq. (3) along the printing path, ``h ← A_k h + B_k u_k`` for every
step k, so one sweep computes ``𝒜 h + ℬ u`` exactly (eq. 6) with nothing stored but the
heights. A_k = I − D K_k Dᵀ is symmetric, so the *adjoint sweep* runs the path backwards:
at step k it first reads ``(ℬᵀ λ)_k = B_kᵀ μ`` and then moves ``μ ← A_k μ``; at the end
``μ = 𝒜ᵀ λ``. Several right-hand sides (*lanes*, e.g. the N horizon steps) share one sweep.

A sweep may cover a *tile* of the grid only (:class:`inkjet.model.tiles.Tile`, a rectangle): the
steps whose nozzle lies in the tile, with every link that leaves the tile closed and every
droplet share that lands outside it dropped. A tile's nodes then equal the whole grid's up
to what crosses its edges, which decays geometrically with the distance (see
:mod:`inkjet.model.halo`); the tile of the whole grid is exact.

The kernels are compiled ahead of time (``common/kernels``, Rust, built at install) and
release the GIL.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from inkjet import _kernels
from inkjet.model.tiles import Tile

LANE_WIDTH = _kernels.LANE_WIDTH
"""Lanes a sweep moves as one block: 8 float64, a cache line (``kernels/src/lanes.rs``).

A compile-time constant of the kernels, so a node's block of lanes is one vector value and
every operation on it a few vector instructions, with no lane loop. Eight, not N = 5: a
whole aligned block is what a store forwards to the next step's load. Other lane counts run
in blocks, the last one padded (a padding lane stays zero: 𝒜 0 = 0, no droplet lands in it).
The sweeps run in storage of whole blocks (see :func:`lane_storage`).
"""

COMMON_STENCIL = 5
"""The stencil size (S × S) inner and edge steps unroll for: the model's droplet is 5 × 5."""

GENERAL, INNER, EDGE = 0, 1, 2
"""The paths a step takes (:meth:`Sweep._step_kinds`); the kernels read them by number."""

_sweep = _kernels.sweep
"""``_sweep(storage, out, volumes, backward, general, *Sweep._args())``.

Forward: state ← 𝒜 state + ℬ volumes. Backward: out += ℬᵀ state, then state ← 𝒜ᵀ state.
The state is the first ``out.shape[1]`` (backward) or ``volumes.shape[1]`` (forward) lanes
of ``storage``, whose rows are the tile's nodes, row-major, each in whole blocks of
LANE_WIDTH lanes. ``general`` sends every step down the general path (bounds checked,
windowed flow), which the inner and edge paths match bit for bit. The storage and the
coefficients are of the sweep's dtype (float64 or float32); out and volumes are float64.
"""

PRECISIONS: dict[str, np.dtype[Any]] = {
    "float64": np.dtype(np.float64),
    "float32": np.dtype(np.float32),
}
"""The dtypes a sweep's state may take (``controller.sweep_precision``)."""


def _droplet_weights(
    centre_x: np.ndarray,
    centre_y: np.ndarray,
    stencil_of: np.ndarray,
    stencils: np.ndarray,
    factors: np.ndarray,
    nx: int,
    ny: int,
    scale: float,
) -> np.ndarray:
    """Height units per volume unit of each step's stencil, renormalised on the grid.

    Near the grid's edge a stencil is cut and renormalised, so every droplet keeps all of
    its volume on the grid (the column sums of ℬ equal the droplet volume).
    """
    weights = np.empty(centre_x.size)
    _kernels.droplet_weights(
        centre_x, centre_y, stencil_of, stencils, factors, int(nx), int(ny), float(scale), weights
    )
    return weights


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

    ``flowability`` is K, a scalar or one value per link of the whole grid, or the tile's
    :class:`TileLinks` already taken from it; ``scale``
    turns the droplets' volume units into the state's height units (mm per pL by default).
    ``dtype`` is the state's and the coefficients' (:data:`PRECISIONS`): float32 sweeps
    run twice the lanes per vector instruction; the right-hand sides and every result
    handed back (but a caller's own :func:`lane_storage` of this dtype) are float64.
    """

    def __init__(
        self,
        tile: Tile,
        path: np.ndarray,
        flowability: float | np.ndarray | TileLinks,
        flow_radius: int,
        droplets: Droplets,
        scale: float,
        dtype: np.dtype[Any] = PRECISIONS["float64"],
    ) -> None:
        grid = tile.grid
        self.tile, self.radius, self.scale = tile, int(flow_radius), float(scale)
        self.dtype = np.dtype(dtype)
        path = np.asarray(path, dtype=np.int64)
        steps = _steps_in(tile, path)
        nodes = path[steps]
        self.nozzle_x, self.nozzle_y = (np.ascontiguousarray(c) for c in grid.coords(nodes))
        self.commanded = tile.local(nodes)
        centres = droplets.centres[steps]
        self.centre_x, self.centre_y = (np.ascontiguousarray(c) for c in grid.coords(centres))
        self.stencil_of = np.ascontiguousarray(droplets.stencil_of[steps])
        stencils = np.ascontiguousarray(droplets.stencils, dtype=float)
        weights = _droplet_weights(
            self.centre_x, self.centre_y, self.stencil_of, stencils,
            np.ascontiguousarray(droplets.factors[steps], dtype=float), grid.nx, grid.ny,
            self.scale,
        )  # fmt: skip
        self.stencils = stencils.astype(self.dtype, copy=False)
        self.weights = weights.astype(self.dtype, copy=False)
        links = flowability if isinstance(flowability, TileLinks) else tile_links(tile, flowability)
        self.kh, self.kv = (k.astype(self.dtype, copy=False) for k in (links.kh, links.kv))
        self.kind, self.corner = self._step_kinds()
        self._storages = _RecentStorages()

    def _step_kinds(self) -> tuple[np.ndarray, np.ndarray]:
        """Per step, what every sweep of every layer would otherwise recompute: its path, and
        its stencil's first node (tile-local, possibly outside the tile).

        A step with flow radius 1 and a stencil of the common size centred on the nozzle
        (so the 3 × 3 window is its centre) is *inner* if the whole stencil lies in the
        tile, else an *edge* step (the nozzle within 2 of the tile's border: stencil and
        window clipped, each point or side tested); every other step is *general*.
        """
        t, size = self.tile, self.stencils.shape[1]
        sx, sy = self.centre_x - size // 2 - t.col0, self.centre_y - size // 2 - t.row0
        held = (
            (self.radius == 1)
            & (size == COMMON_STENCIL)
            & (self.centre_x == self.nozzle_x) & (self.centre_y == self.nozzle_y)
        )  # fmt: skip
        whole = (sx >= 0) & (sx + size <= t.cols) & (sy >= 0) & (sy + size <= t.rows)
        kind = np.where(held, np.where(whole, INNER, EDGE), GENERAL).astype(np.int8)
        return kind, sy * t.cols + sx

    def _args(self) -> tuple[Any, ...]:
        t = self.tile
        return (
            t.row0, t.rows, t.col0, t.cols, self.radius, self.nozzle_x, self.nozzle_y,
            self.commanded, self.centre_x, self.centre_y, self.stencil_of, self.stencils,
            self.weights, self.kh, self.kv, self.kind, self.corner,
        )  # fmt: skip

    def forward(
        self,
        heights: np.ndarray,
        volumes: np.ndarray,
        overwrite: bool = False,
        *,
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
        accumulate: bool = False,
        *,
        general: bool = False,
    ) -> tuple[np.ndarray, np.ndarray]:
        """(𝒜ᵀ λ, ℬᵀ λ) for lanes stacked as columns.

        ``overwrite`` lets the sweep run in ``prices`` itself (as :meth:`forward`);
        ``out`` (tile nodes, lanes) receives ℬᵀ λ instead of a new array, or with
        ``accumulate`` has it added (a caller that zeroes ``out`` as it reads it saves
        the sweep a pass over it). ``general``: the general path only.
        """
        lanes = prices.shape[1]
        if out is None:
            out = np.zeros((self.tile.n, lanes))
        elif not accumulate:
            out.fill(0.0)
        swept = self._run(
            prices, overwrite, lambda s: _sweep(s, out, s[:0, :lanes], True, general, *self._args())
        )
        return swept, out

    def _run(
        self, lanes: np.ndarray, overwrite: bool, sweep_in: Callable[[np.ndarray], None]
    ) -> np.ndarray:
        """Run ``sweep_in`` on padded storage holding ``lanes`` (tile nodes, m); the result.

        With ``overwrite`` the result is ``lanes`` (no copy if they are lane storage of the
        sweep's dtype); else a new float64 array.
        """
        storage = self._storages.of(lanes) if overwrite else None
        if storage is not None and storage.dtype == self.dtype:
            sweep_in(storage)
            return lanes
        nodes, count = np.shape(lanes)
        storage = lane_storage(nodes, count, self.dtype)
        storage[:] = lanes
        padded = _storage_of(storage)
        assert padded is not None, "lane_storage's own layout"
        sweep_in(padded)
        if overwrite:
            lanes[...] = storage
            return lanes
        return storage if self.dtype == np.float64 else storage.astype(np.float64)


def _steps_in(tile: Tile, path: np.ndarray, chunk: int = 1 << 22) -> np.ndarray:
    """The steps whose nozzle lies in ``tile``, in path order.

    Taken a chunk of the path at a time: the test's temporaries (node coordinates) are then
    chunk-sized, not path-sized (0.85 GB on a production tray).
    """
    found = [
        np.flatnonzero(tile.contains(path[first : first + chunk])) + first
        for first in range(0, path.size, chunk)
    ]
    return np.concatenate(found) if found else np.zeros(0, dtype=np.int64)


ALIGNMENT = 64
"""Bytes a lane storage's first block is aligned to: a cache line, which a block of 8
float64 lanes fills (two of float32), so no block straddles two lines (a vector load or
store across lines is split, and a split store is not forwarded to the next step's load of
the same block)."""


def lane_storage(
    nodes: int, lanes: int, dtype: np.dtype[Any] = PRECISIONS["float64"]
) -> np.ndarray:
    """Zeroed (nodes, lanes) lanes that a sweep of ``dtype`` with ``overwrite`` runs in
    directly.

    They are the first ``lanes`` columns of rows padded to whole blocks of LANE_WIDTH, in a
    buffer of their own that starts at an :data:`ALIGNMENT` boundary.
    """
    width, item = _padded(lanes), np.dtype(dtype).itemsize
    buffer = np.zeros(nodes * width + ALIGNMENT // item, dtype=dtype)
    first = -buffer.ctypes.data % ALIGNMENT // item
    return buffer[first : first + nodes * width].reshape(nodes, width)[:, :lanes]


def _padded(lanes: int) -> int:
    return -(-lanes // LANE_WIDTH) * LANE_WIDTH


def _storage_of(lanes: np.ndarray) -> np.ndarray | None:
    """The padded storage whose first columns ``lanes`` are, if it is :func:`lane_storage`."""
    buffer = lanes.base if isinstance(lanes, np.ndarray) else None
    if buffer is None or buffer.ndim != 1 or lanes.ndim != 2:
        return None
    nodes, width, item = lanes.shape[0], _padded(lanes.shape[1]), buffer.itemsize
    start = lanes.ctypes.data - buffer.ctypes.data
    if (
        buffer.dtype not in PRECISIONS.values()
        or not buffer.flags.c_contiguous
        or buffer.size != nodes * width + ALIGNMENT // item
        or lanes.strides != (width * item, item)
        or lanes.ctypes.data % ALIGNMENT
        or not 0 <= start < ALIGNMENT
    ):
        return None
    first = start // item
    return buffer[first : first + nodes * width].reshape(nodes, width)


class _RecentStorages:
    """:func:`_storage_of` for the few arrays a share sweeps in every iteration, remembered.

    Finding the storage reads the arrays' addresses, which costs about as much as a small
    tile's vector work; an array object's memory never moves, so the answer for the same
    object holds as long as it lives, and the entries keep their arrays alive.
    """

    size = 4

    def __init__(self) -> None:
        self._known: dict[int, tuple[np.ndarray, np.ndarray | None]] = {}

    def of(self, lanes: np.ndarray) -> np.ndarray | None:
        known = self._known.get(id(lanes))
        if known is not None and known[0] is lanes:
            return known[1]
        storage = _storage_of(lanes)
        if len(self._known) >= self.size:
            self._known.pop(next(iter(self._known)))
        self._known[id(lanes)] = (lanes, storage)
        return storage


@dataclass(frozen=True)
class TileLinks:
    """K of the links from each tile node to +x (``kh``) and to +y (``kv``), one per node
    each (:func:`tile_links`): computed once by a caller that sweeps one tile a part of its
    path at a time (the plant's layer)."""

    kh: np.ndarray
    kv: np.ndarray


def tile_links(tile: Tile, flowability: float | np.ndarray) -> TileLinks:
    """K of the links from each tile node to +x and to +y, one per node each.

    A link that leaves the tile is closed, K = 0; so node n's links are element n of each.
    """
    g = tile.grid
    k = np.broadcast_to(np.asarray(flowability, dtype=float), (g.n_links,))
    horizontal = k[: g.n_horizontal_links].reshape(g.ny, g.nx - 1)
    vertical = k[g.n_horizontal_links :].reshape(g.ny - 1, g.nx)
    rows, cols = slice(tile.row0, tile.row0 + tile.rows), slice(tile.col0, tile.col0 + tile.cols)
    kh, kv = np.zeros((tile.rows, tile.cols)), np.zeros((tile.rows, tile.cols))
    kh[:, :-1] = horizontal[rows, tile.col0 : tile.col0 + tile.cols - 1]
    kv[:-1] = vertical[tile.row0 : tile.row0 + tile.rows - 1, cols]
    return TileLinks(kh.reshape(tile.n), kv.reshape(tile.n))
