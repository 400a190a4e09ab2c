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

from inkjet.lanes import element, get_lanes, load, put_lanes, store, zeros
from inkjet.tiles import Tile

_JIT = {"cache": True, "nogil": True, "error_model": "numpy"}

LANE_WIDTH = 8
"""Lanes a sweep moves as one block, one lane vector (:mod:`inkjet.lanes`): 8 float64, a cache line.

A compile-time constant, so a node's block of lanes is one SIMD value and every operation
on it one vector instruction, with no lane loop or alias checks. Eight, not N = 5: a whole
aligned block is what a store forwards to the next step's load (5 lanes take a vector and
a scalar per access, and were slower). Other lane counts run in blocks, the last one
padded (a padding lane stays zero: 𝒜 0 = 0, no droplet lands in it).
The sweeps run in storage of whole blocks (see :func:`lane_storage`).
"""
W = LANE_WIDTH


@numba.njit(inline="always", **_JIT)
def _get(array, at):  # pragma: no cover - compiled
    """The block of W lanes at element ``at`` of a flat array, as one vector."""
    return load(array, at, W)


@numba.njit(**_JIT)
def _flow(
    state, flux, x0, x1, y0, y1, row0, col0, cols, step, offset, kh, kv
):  # fmt: skip  # pragma: no cover - compiled
    """One block ← A_k block on the window [x0, x1] × [y0, y1] (global rows and columns).

    ``state`` is the storage flattened: node n's block is the vector at ``n · step + offset``
    (``step`` the elements per node, ``offset`` the block's first lane), node (y, x) is
    ``n = (y − row0) · cols + x − col0``, and so is the link from it to +x in ``kh`` and to
    +y in ``kv``. Every flux is taken from the old state first, then applied link by link
    (horizontal, then vertical links).
    """
    down = cols * step  # to the node one row down
    m = 0
    for y in range(y0, y1 + 1):
        base = (y - row0) * cols - col0
        for x in range(x0, x1):
            a = (base + x) * step + offset
            store(flux, m * W, kh[base + x] * (_get(state, a) - _get(state, a + step)))
            m += 1
    for y in range(y0, y1):
        base = (y - row0) * cols - col0
        for x in range(x0, x1 + 1):
            a = (base + x) * step + offset
            store(flux, m * W, kv[base + x] * (_get(state, a) - _get(state, a + down)))
            m += 1
    m = 0
    for y in range(y0, y1 + 1):
        base = (y - row0) * cols - col0
        for x in range(x0, x1):
            _exchange(state, (base + x) * step + offset, step, _get(flux, m * W))
            m += 1
    for y in range(y0, y1):
        base = (y - row0) * cols - col0
        for x in range(x0, x1 + 1):
            _exchange(state, (base + x) * step + offset, down, _get(flux, m * W))
            m += 1


@numba.njit(inline="always", **_JIT)
def _exchange(state, a, apart, flux):  # pragma: no cover - compiled
    """The flux leaves the node whose block is at ``a`` for the one ``apart`` further on."""
    store(state, a, _get(state, a) - flux)
    store(state, a + apart, _get(state, a + apart) + flux)


@numba.njit(inline="always", **_JIT)
def _flow_3x3(state, node, cols, step, offset, kh, kv):  # pragma: no cover - compiled
    """One block ← A_k block on an interior 3 × 3 window (flow radius 1), in registers.

    ``node`` is the window's first node (storage as in :func:`_flow`); the same sums in the
    same order as :func:`_flow`, so either gives the same bits.
    """
    centre, line = (node + cols + 1) * step + offset, cols * step
    window = _window(state, centre, line, step, True, True, True, True)
    window = _flowed(window, node, cols, kh, kv, True, True, True, True)
    _put_window(state, centre, line, step, window, True, True, True, True)


@numba.njit(inline="always", **_JIT)
def _window(state, centre, line, step, top, bottom, left, right):  # pragma: no cover - compiled
    """The 3 × 3 blocks around the block at element ``centre``, row by row (``line``, ``step``
    as in :func:`_droplet`). ``top``, ``bottom``, ``left``, ``right``: whether that side's row
    or column is in the tile; one that is not loads the centre's row or column again (in the
    storage, and never used)."""
    up, down = line if top else 0, line if bottom else 0
    back, on = step if left else 0, step if right else 0
    a0, a2 = centre - up, centre + down
    return (
        _get(state, a0 - back), _get(state, a0), _get(state, a0 + on),
        _get(state, centre - back), _get(state, centre), _get(state, centre + on),
        _get(state, a2 - back), _get(state, a2), _get(state, a2 + on),
    )  # fmt: skip


@numba.njit(inline="always", **_JIT)
def _put_window(
    state, centre, line, step, blocks, top, bottom, left, right
):  # fmt: skip  # pragma: no cover - compiled
    """Stores what :func:`_window` loads, the blocks in the tile only."""
    for i in range(3):
        if (i != 0 or top) and (i != 2 or bottom):
            for j in range(3):
                if (j != 0 or left) and (j != 2 or right):
                    store(state, centre + (i - 1) * line + (j - 1) * step, blocks[3 * i + j])


@numba.njit(inline="always", **_JIT)
def _flowed(window, node, cols, kh, kv, top, bottom, left, right):  # pragma: no cover - compiled
    """A_k on a 3 × 3 window's blocks (:func:`_window`) whose first node is ``node``.

    A side outside the tile (its flag False) takes its links out of every sum and leaves
    the other terms in their order, which is :func:`_flow` on the window clipped to the tile;
    its blocks come back as they are, unused.
    """
    n1, n2 = node + cols, node + 2 * cols
    h00, h01 = _link(kh, node, top and left), _link(kh, node + 1, top and right)
    h10, h11 = _link(kh, n1, left), _link(kh, n1 + 1, right)
    h20, h21 = _link(kh, n2, bottom and left), _link(kh, n2 + 1, bottom and right)
    v00, v01 = _link(kv, node, top and left), _link(kv, node + 1, top)
    v02 = _link(kv, node + 2, top and right)
    v10, v11 = _link(kv, n1, bottom and left), _link(kv, n1 + 1, bottom)
    v12 = _link(kv, n1 + 2, bottom and right)
    s00, s01, s02, s10, s11, s12, s20, s21, s22 = window
    f0, f1 = h00 * (s00 - s01), h01 * (s01 - s02)
    f2, f3 = h10 * (s10 - s11), h11 * (s11 - s12)
    f4, f5 = h20 * (s20 - s21), h21 * (s21 - s22)
    g0, g1, g2 = v00 * (s00 - s10), v01 * (s01 - s11), v02 * (s02 - s12)
    g3, g4, g5 = v10 * (s10 - s20), v11 * (s11 - s21), v12 * (s12 - s22)
    return (
        s00 - f0 - g0,
        _minus(_plus(s01, f0, left), f1, right) - g1,
        s02 + f1 - g2,
        _minus(_plus(s10 - f2, g0, top), g3, bottom),
        _minus(_plus(_minus(_plus(s11, f2, left), f3, right), g1, top), g4, bottom),
        _minus(_plus(s12 + f3, g2, top), g5, bottom),
        s20 - f4 + g3,
        _minus(_plus(s21, f4, left), f5, right) + g4,
        s22 + f5 + g5,
    )


@numba.njit(inline="always", **_JIT)
def _link(k, at, inside):  # pragma: no cover - compiled
    """K of the link at element ``at`` of ``k``, read only if it is ``inside`` the tile."""
    return element(k, at) if inside else 0.0


@numba.njit(inline="always", **_JIT)
def _plus(value, term, inside):  # pragma: no cover - compiled
    """``value + term`` if the term's link is ``inside`` the tile, else ``value`` itself."""
    return value + term if inside else value


@numba.njit(inline="always", **_JIT)
def _minus(value, term, inside):  # pragma: no cover - compiled
    """``value - term`` if the term's link is ``inside`` the tile, else ``value`` itself."""
    return value - term if inside else value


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


COMMON_STENCIL = 5
"""The stencil size (S × S) inner and edge steps unroll for: the model's droplet is 5 × 5."""

GENERAL, INNER, EDGE = 0, 1, 2
"""The paths a step takes (:meth:`Sweep._step_kinds`)."""

_MINUS_ZERO = -0.0
"""Where a sum of stencil terms starts: −0.0 + x is x for every x, so the start costs no add."""


@numba.njit(inline="always", **_JIT)
def _droplet(
    state, droplet, backward, whole, stencils, st, first, y0, x0, row0, row1, col0, col1, line,
    step,
):  # fmt: skip  # pragma: no cover - compiled
    """Forward: state += stencil ⊗ droplet (B_k u_k). Backward: stencilᵀ state (B_kᵀ μ).

    ``droplet`` is a lane vector; the result is the backward sum (forward: ``droplet``).
    The stencil ``stencils[st]``'s first node is (y0, x0), its block at element ``first``;
    ``line`` and ``step`` lead to the next row's block and the next column's. ``whole``: the
    stencil lies in the storage's rows and columns, so nothing is checked; a whole stencil
    of the common size runs with a constant size.
    """
    size = stencils.shape[1]
    if whole and size == COMMON_STENCIL:
        return _stencil(
            state, droplet, backward, True, stencils, st, COMMON_STENCIL, first, y0, x0, row0,
            row1, col0, col1, line, step, _nothing_held(), False,
        )  # fmt: skip
    return _stencil(
        state, droplet, backward, whole, stencils, st, size, first, y0, x0, row0, row1, col0,
        col1, line, step, _nothing_held(), False,
    )  # fmt: skip


@numba.njit(inline="always", **_JIT)
def _nothing_held():  # pragma: no cover - compiled
    """What :func:`_stencil` is given as ``held`` when it loads every block."""
    z = zeros(W)
    return (z, z, z, z, z, z, z, z, z)


@numba.njit(inline="always", **_JIT)
def _stencil(
    state, droplet, backward, whole, stencils, st, size, first, y0, x0, row0, row1, col0, col1,
    line, step, held, centred,
):  # fmt: skip  # pragma: no cover - compiled
    """:func:`_droplet` for a stencil of ``size`` × ``size`` (a constant when inlined with one).

    B_kᵀ μ is summed in a fixed order that is not one chain: each row of the stencil left
    to right, the even rows' sums and the odd rows' in turn, then the two. For 5 × 5 that
    is 5 independent chains of 4 adds and 3 adds after them, not 25 adds in a row. A term
    outside the tile is left out of its row, so a whole stencil gives the same bits here
    with and without the range tests, whichever path or tile sweeps the step. ``centred``:
    the 3 × 3 blocks around the centre are ``held``, not loaded (the same values).
    """
    half = size // 2
    even = odd = _MINUS_ZERO * zeros(W)  # the sums of the even and of the odd rows
    for dy in range(size):
        row = _MINUS_ZERO * zeros(W)
        if whole or row0 <= y0 + dy <= row1:
            for dx in range(size):
                if whole or col0 <= x0 + dx <= col1:
                    w = stencils[st, dy, dx]
                    a = first + dy * line + dx * step
                    if centred and abs(dy - half) <= 1 and abs(dx - half) <= 1:
                        value = held[3 * (dy - half + 1) + dx - half + 1]
                    else:
                        value = _get(state, a)
                    if backward:
                        row += w * value
                    else:
                        store(state, a, value + w * droplet)
        if dy % 2 == 0:
            even += row
        else:
            odd += row
    return even + odd if backward else droplet


@numba.njit(**_JIT)
def _sweep(
    storage, out, volumes, backward, general, row0, rows, col0, cols, radius, nozzle_x,
    nozzle_y, commanded, centre_x, centre_y, stencil_of, stencils, weights, kh, kv, kind,
    corner,
):  # fmt: skip  # pragma: no cover - compiled
    """Forward: state ← 𝒜 state + ℬ volumes. Backward: out += ℬᵀ state, then state ← 𝒜ᵀ state.

    The state is the first ``out.shape[1]`` (backward) or ``volumes.shape[1]`` (forward)
    lanes of ``storage``, whose rows are the nodes of grid rows [row0, row0 + rows) and
    columns [col0, col0 + cols), row-major, each in whole blocks of W lanes. One body for
    both directions (:func:`_steps`, compiled once for each with the direction a constant)
    keeps them each other's exact transpose. ``kind`` and ``corner`` are :class:`Sweep`'s
    per-step precomputation. ``general`` sends every step down the general path (bounds
    checked, windowed flow), which the inner and edge paths must match bit for bit.
    """
    flux = np.empty((2 * (2 * radius + 1) * (2 * radius) + 1) * W)
    _swept(
        storage.reshape(storage.size), flux, storage.shape[1] // W, out, volumes, backward,
        general, row0, rows, col0, cols, radius, nozzle_x, nozzle_y, commanded, centre_x,
        centre_y, stencil_of, stencils, weights, kh, kv, kind, corner,
    )  # fmt: skip


@numba.njit(_nrt=False, **_JIT)
def _swept(
    state, flux, blocks, out, volumes, backward, general, row0, rows, col0, cols, radius,
    nozzle_x, nozzle_y, commanded, centre_x, centre_y, stencil_of, stencils, weights, kh, kv,
    kind, corner,
):  # fmt: skip  # pragma: no cover - compiled
    """:func:`_sweep` on the flat storage, with its flux buffer.

    Compiled without the runtime's reference counting (numba's ``_nrt`` option): nothing
    here allocates or keeps an array, and the counts numba leaves on the arrays handed to
    inlined helpers in branches (calls into the runtime, each a ``vzeroupper``) cost more
    than a step's arithmetic.
    """
    if backward:
        _steps(
            state, flux, blocks, out, volumes, True, general, row0, rows, col0, cols, radius,
            nozzle_x, nozzle_y, commanded, centre_x, centre_y, stencil_of, stencils, weights,
            kh, kv, kind, corner,
        )  # fmt: skip
    else:
        _steps(
            state, flux, blocks, out, volumes, False, general, row0, rows, col0, cols, radius,
            nozzle_x, nozzle_y, commanded, centre_x, centre_y, stencil_of, stencils, weights,
            kh, kv, kind, corner,
        )  # fmt: skip


@numba.njit(inline="always", **_JIT)
def _steps(
    state, flux, blocks, out, volumes, backward, general, row0, rows, col0, cols, radius,
    nozzle_x, nozzle_y, commanded, centre_x, centre_y, stencil_of, stencils, weights, kh, kv,
    kind, corner,
):  # fmt: skip  # pragma: no cover - compiled
    """The sweep's steps in one direction: :func:`_swept` with ``backward`` a constant."""
    lanes = out.shape[1] if backward else volumes.shape[1]
    zero = zeros(W)
    step, line = blocks * W, cols * blocks * W  # to the next column's block, the next row's
    row1, col1 = row0 + rows - 1, col0 + cols - 1
    size = stencils.shape[1]
    steps = nozzle_x.size
    for offset in range(0, lanes, W):  # the first lane of a block
        used = min(W, lanes - offset)  # the block's lanes that hold a right-hand side
        for i in range(steps):
            k = steps - 1 - i if backward else i
            st = stencil_of[k]
            if backward:
                droplet = zero
            else:  # a padding lane gets no droplet
                droplet = weights[k] * get_lanes(volumes, commanded[k], offset, used, W)
            path = GENERAL if general else kind[k]
            if path == INNER:
                pushed = _held_step(
                    state, droplet, backward, True, stencils, st, corner[k], 0, 0, 0, 0, 0, 0,
                    cols, line, step, offset, kh, kv,
                )  # fmt: skip
            elif path == EDGE:
                pushed = _held_step(
                    state, droplet, backward, False, stencils, st, corner[k],
                    centre_y[k] - COMMON_STENCIL // 2, centre_x[k] - COMMON_STENCIL // 2, row0,
                    row1, col0, col1, cols, line, step, offset, kh, kv,
                )  # fmt: skip
            else:
                y0, x0 = centre_y[k] - size // 2, centre_x[k] - size // 2
                whole = (
                    row0 <= y0 and y0 + size <= row1 + 1 and col0 <= x0 and x0 + size <= col1 + 1
                )
                whole = whole and not general
                first = ((y0 - row0) * cols + x0 - col0) * step + offset
                if backward:  # (ℬᵀ μ)_k = B_kᵀ μ before A_k acts
                    pushed = _droplet(
                        state, zero, True, whole, stencils, st, first, y0, x0, row0, row1, col0,
                        col1, line, step,
                    )  # fmt: skip
                cx, cy = nozzle_x[k], nozzle_y[k]
                left, right = max(cx - radius, col0), min(cx + radius, col1)
                top, bottom = max(cy - radius, row0), min(cy + radius, row1)
                if radius == 1 and right - left == 2 and bottom - top == 2 and not general:
                    node = (top - row0) * cols + left - col0
                    _flow_3x3(state, node, cols, step, offset, kh, kv)
                else:
                    _flow(
                        state, flux, left, right, top, bottom, row0, col0, cols, step, offset,
                        kh, kv,
                    )  # fmt: skip
                if not backward:  # h ← A_k h + B_k u_k
                    pushed = _droplet(
                        state, droplet, False, whole, stencils, st, first, y0, x0, row0, row1,
                        col0, col1, line, step,
                    )  # fmt: skip
            if backward:
                earlier = get_lanes(out, commanded[k], offset, used, W)
                put_lanes(out, commanded[k], offset, used, earlier + weights[k] * pushed)


@numba.njit(inline="always", **_JIT)
def _held_step(
    state, droplet, backward, whole, stencils, st, corner, y0, x0, row0, row1, col0, col1, cols,
    line, step, offset, kh, kv,
):  # fmt: skip  # pragma: no cover - compiled
    """An inner or an edge step (see :meth:`Sweep._step_kinds`): as the general path, but the
    3 × 3 window's blocks, the stencil's centre, are loaded once and stored once, and held
    in registers between the droplet and the flow. The result is as :func:`_droplet`'s.

    ``whole`` (a constant): an inner step, nothing checked. Else an edge step: the stencil
    is clipped to the tile's rows [row0, row1] and columns [col0, col1] as in
    :func:`_stencil` (its first node (y0, x0)), and so is the window, as in :func:`_flowed`.
    """
    half = COMMON_STENCIL // 2
    top, bottom = whole or row0 < y0 + half, whole or y0 + half < row1
    left, right = whole or col0 < x0 + half, whole or x0 + half < col1
    first = corner * step + offset
    centre = first + half * (line + step)  # the window's centre block
    held = _window(state, centre, line, step, top, bottom, left, right)
    if backward:  # (ℬᵀ μ)_k = B_kᵀ μ before A_k acts
        droplet = _stencil(
            state, droplet, True, whole, stencils, st, COMMON_STENCIL, first, y0, x0, row0, row1,
            col0, col1, line, step, held, True,
        )  # fmt: skip
    node = corner + (half - 1) * (cols + 1)  # the window's first node
    held = _flowed(held, node, cols, kh, kv, top, bottom, left, right)
    if backward:
        _put_window(state, centre, line, step, held, top, bottom, left, right)
        return droplet
    return _stencil(
        state, droplet, False, whole, stencils, st, COMMON_STENCIL, first, y0, x0, row0, row1,
        col0, col1, line, step, held, True,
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
        steps = _steps_in(tile, path)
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

    def _args(self) -> tuple:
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
        accumulate: bool = False,
    ) -> tuple[np.ndarray, np.ndarray]:
        """(𝒜ᵀ λ, ℬᵀ λ) for lanes stacked as columns.

        ``overwrite`` lets the sweep run in ``prices`` itself (as :meth:`forward`);
        ``out`` (tile nodes, lanes) receives ℬᵀ λ instead of a new array, or with
        ``accumulate`` has it added (a caller that zeroes ``out`` as it reads it saves
        the sweep a pass over it).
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

        With ``overwrite`` the result is ``lanes`` (no copy if they are lane storage).
        """
        storage = self._storages.of(lanes) if overwrite else None
        if storage is not None:
            sweep_in(storage)
            return lanes
        storage = lane_storage(*np.shape(lanes))
        storage[:] = lanes
        sweep_in(_storage_of(storage))
        if overwrite:
            lanes[...] = storage
            return lanes
        return storage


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
"""Bytes a lane storage's first block is aligned to: a cache line, which a block of 8 lanes
fills, so no block straddles two lines (a vector load or store across lines is split, and a
split store is not forwarded to the next step's load of the same block)."""


def lane_storage(nodes: int, lanes: int) -> np.ndarray:
    """Zeroed (nodes, lanes) float64 lanes that a sweep with ``overwrite`` runs in directly.

    They are the first ``lanes`` columns of rows padded to whole blocks of LANE_WIDTH, in a
    buffer of their own that starts at an :data:`ALIGNMENT` boundary.
    """
    width = _padded(lanes)
    buffer = np.zeros(nodes * width + ALIGNMENT // 8)
    first = -buffer.ctypes.data % ALIGNMENT // 8
    return buffer[first : first + nodes * width].reshape(nodes, width)[:, :lanes]


def _padded(lanes: int) -> int:
    return -(-lanes // LANE_WIDTH) * LANE_WIDTH


def _storage_of(lanes: np.ndarray) -> np.ndarray | None:
    """The padded storage whose first columns ``lanes`` are, if it is :func:`lane_storage`."""
    buffer = lanes.base if isinstance(lanes, np.ndarray) else None
    if buffer is None or buffer.ndim != 1 or lanes.ndim != 2:
        return None
    nodes, width = lanes.shape[0], _padded(lanes.shape[1])
    start = lanes.ctypes.data - buffer.ctypes.data
    if (
        buffer.dtype != np.float64
        or not buffer.flags.c_contiguous
        or buffer.size != nodes * width + ALIGNMENT // 8
        or lanes.strides != (width * 8, 8)
        or lanes.ctypes.data % ALIGNMENT
        or not 0 <= start < ALIGNMENT
    ):
        return None
    return buffer[start // 8 : start // 8 + nodes * width].reshape(nodes, width)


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


def _tile_links(tile: Tile, flowability: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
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
    return kh.reshape(tile.n), kv.reshape(tile.n)
