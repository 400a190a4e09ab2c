"""A share of Algorithm 1: the regions one process holds, and its lines 6 and 8 (paper §IV-C).

:class:`Share` computes the local minima of L_j (line 6), its block of the dual gradient
∇g = F x − z (line 8), the direction its dual step moves along, and the partial sums from
which the coordinator's rule (:mod:`inkjet.mpc.price_step`) forms γ^s (line 9) and the stop
test (line 11). The price update itself (line 10) is where the step arrives: in
:class:`~inkjet.mpc.algorithm.ShareRun`, through :mod:`inkjet.mpc.iterates`. F is never
stored: 𝒜 and ℬ are applied once per iteration for all N horizon steps by sweeps of the
step model over the share's tile: its regions' rectangle and a halo (:mod:`inkjet.model.sweep`).

H is diagonal and the box acts node by node, so the local minima, and with them every
iterate, do not depend on how the grid is split: shares only distribute the work.
"""

from __future__ import annotations

from functools import cached_property
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
import piqp
import scipy.sparse as sp

from inkjet import _kernels
from inkjet.model.regions import Region
from inkjet.model.sweep import lane_storage
from inkjet.model.tiles import Tile
from inkjet.mpc.problem import LayerQP

if TYPE_CHECKING:
    from inkjet.config import DualStep, LocalSolver

NODE_BLOCK_FACTOR = 0.4
"""ρ: the part of 𝒜 and of ℬℬᵀ/(ℬℬᵀ1) a node's lane block keeps (:meth:`Share.scaled_gradient`).

Both are smoothing: they pass a smooth mode whole and damp the grid's finest (𝒜 keeps 0.006
of a checkerboard at the tray's pitch). A block that takes them as ρ for every mode is exact
for none; over modes that both pass by one factor α ∈ [0, 1], the spread (largest over
smallest) of the true curvature's ratio to the block's is least at ρ = 0.375–0.475 for
N = 3 … 10 with Q = P and R/Q from 0.01 to 1: 14 at N = 5, R/Q = 0.1, against 169 for
ρ = 0 or 1. At N = 1 there is no horizon to couple and every ρ gives the same bound; the
blocks then cost iterations (19–23 per layer against the unscaled step's 18), so ``scaled-bb``
takes no metric at N = 1 (:func:`inkjet.mpc.price_step.lane_metric`). docs/benchmarks.md."""


class LayerOperator(Protocol):
    """𝒜 and ℬ on one tile, in the QP's scaled units, for lanes stacked as columns.

    :class:`inkjet.model.sweep.Sweep` is the one the controllers use; the whole grid's is exact.
    (Its keyword-only ``general``, for tests of its paths, is no part of this protocol.)
    """

    tile: Tile
    dtype: np.dtype[Any]
    """The sweeps' state: the share's lane storage is made of it."""

    def forward(
        self, heights: np.ndarray, volumes: np.ndarray, overwrite: bool = False
    ) -> np.ndarray: ...

    def adjoint(
        self,
        prices: np.ndarray,
        overwrite: bool = False,
        out: np.ndarray | None = None,
        accumulate: bool = False,
    ) -> tuple[np.ndarray, np.ndarray]: ...


class Share:
    """The regions one process holds, and their part of Algorithm 1 (lines 6 and 8).

    The share owns the nodes of its regions; its operator covers the rectangle of those
    nodes widened on each side by the forward sweep's reach and then the adjoint's
    (:meth:`inkjet.model.tiles.Halos.chained`): the local minimum (e, u) is then exact on the own
    nodes and the forward reach around them, which is what the forward sweep of the
    gradient needs to be exact on the own nodes. So a share needs λ on its tile, never its
    neighbours' primal values; vectors are (nodes, N), one lane per horizon step, on the
    tile (λ, e, u, ū) or on the own nodes (z, ∇g). Per lane i (eq. 12, e_0 measured)::

        (F x)_i  = e_i − 𝒜 e_{i−1} − ℬ u_{i−1}           one forward sweep, N lanes
        Fᵀ λ     = (λ_i − 𝒜ᵀ λ_{i+1}  for e_i,  −ℬᵀ λ_{i+1} for u_i)   one adjoint sweep
    """

    def __init__(
        self,
        qp: LayerQP,
        regions: list[Region],
        operator: LayerOperator,
        solver: LocalSolver = "closed_form",
        dual_step: DualStep = "scaled-bb",
    ) -> None:
        if not regions:
            raise ValueError("a share holds at least one region")
        regions = sorted(regions, key=lambda r: r.index)
        self.qp, self.regions, self.operator, self.solver = qp, regions, operator, solver
        self.dual_step = dual_step
        tile = operator.tile
        self.tile = tile
        self.nodes = np.sort(np.concatenate([r.nodes for r in regions]))
        if not tile.contains(self.nodes).all():
            raise ValueError("the operator's tile does not cover the share's nodes")
        self.own_rows = tile.local(self.nodes)  # the own rows of tile vectors, as indices
        self.own = as_slice(self.own_rows)  # the same, as a slice where they are one run
        self.where = as_slice(self.nodes)  # and of whole-grid vectors
        # The share's vectors' rows (node order) region by region, in the order the partial
        # sums add them; the tile's rows in the same order.
        self._region_rows = np.concatenate([np.searchsorted(self.nodes, r.nodes) for r in regions])
        self._region_starts = np.cumsum([0] + [r.nodes.size for r in regions])
        self._tile_rows = self.own_rows[self._region_rows]
        big_n = qp.horizon
        self.error_weight = np.array([qp.weights.q] * (big_n - 1) + [qp.weights.p])
        self._error_factor = 1.0 / (-2.0 * self.error_weight)  # e = dual · this (line 6)
        self.lower, self.upper = qp.v_min / qp.v_nominal, qp.v_max / qp.v_nominal
        own_count = self.nodes.size
        self.z = np.zeros((own_count, big_n))
        self.c_u = np.zeros((tile.n, big_n))
        # Buffers reused every iteration (fresh tile-sized arrays cost page faults):
        # e and u of the last local minimum, apart: the forward sweep reads u, ∇g reads e
        self.errors, self.inputs = np.zeros((tile.n, big_n)), np.zeros((tile.n, big_n))
        precision = operator.dtype
        self._moved = lane_storage(tile.n, big_n, precision)  # the adjoint sweep's: 𝒜ᵀ λ
        self._pushed = np.zeros((tile.n, big_n))  # ℬᵀ λ, zeroed again as it is read
        self._previous_errors = lane_storage(tile.n, big_n, precision)  # the forward sweep's
        self._z_by_region = np.zeros((own_count, big_n))  # z in the sums' row order

    @property
    def size(self) -> int:
        return int(self.nodes.size)

    def layer_data(
        self, heights: np.ndarray, references: np.ndarray, u_ref: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """z on the own nodes and c_u on the tile from its scan, references (mm) and ū (pL).

        ``heights`` is (tile nodes,), ``references`` r_0 … r_N (N+1, tile nodes), ``u_ref``
        ū_0 … ū_{N−1} (N, tile nodes). z_1 = 𝒜 h − r_1, z_{i+1} = 𝒜 r_i − r_{i+1} (eq. 12),
        all in one forward sweep; c_u = −2 R ū.
        """
        qp, big_n = self.qp, self.qp.horizon
        ell = qp.layer_height
        r = np.asarray(references, dtype=float) / ell
        lanes = np.column_stack([np.asarray(heights, dtype=float) / ell, *r[1:big_n]])
        moved = self.operator.forward(lanes, np.zeros_like(lanes))
        z = moved[self.own] - r[1:].T[self.own]
        c_u = -2.0 * qp.weights.r * np.asarray(u_ref, dtype=float).T / qp.v_nominal
        return z, c_u

    def start_layer(self, z: np.ndarray, c_u: np.ndarray) -> None:
        """Take this layer's z_j and c_j and forget the previous layer's iterates."""
        self.z, self.c_u = np.asarray(z, dtype=float), np.ascontiguousarray(c_u, dtype=float)
        self._z_by_region[:] = self.z[self._region_rows]

    def local_minimum(
        self, prices: np.ndarray, staged: bool = False
    ) -> tuple[np.ndarray, np.ndarray]:
        """(e, u) = argmin L for the tile's prices λ (tile nodes, N): Alg. 1 line 6.

        On the whole tile, exact on the own nodes and the forward reach around them. e and u are
        :attr:`errors` and :attr:`inputs`, overwritten by the next call. ``staged``: the last
        :meth:`ascend` moved these prices and left a copy where the adjoint sweeps (it
        sweeps in place), so they need not be copied again.
        """
        big_n = self.qp.horizon
        # (Fᵀλ)_e = λ_i − 𝒜ᵀλ_{i+1} (λ_N alone), (Fᵀλ)_u = −ℬᵀλ_{i+1}
        if not staged:
            np.copyto(self._moved, prices)
        a, b = self.operator.adjoint(self._moved, overwrite=True, out=self._pushed, accumulate=True)
        errors, inputs = self.errors, self.inputs
        if self.solver == "closed_form":
            # H diagonal and a box: the minimiser is the clipped stationary point; e_{i−1}
            # goes straight where the gradient's forward sweep starts from.
            _kernels.clipped_stationary_point(
                prices, a, self._error_factor, b.reshape(-1), self.c_u.reshape(-1),
                -2.0 * self.qp.weights.r, self.lower, self.upper, errors, inputs.reshape(-1),
                self._previous_errors,
            )  # fmt: skip
            return errors, inputs
        dual_e = prices.copy()
        dual_e[:, :-1] -= a[:, 1:]
        linear_u = self.c_u - b
        b.fill(0.0)
        m = self.tile.n
        hessian = np.concatenate(
            [np.tile(2.0 * self.error_weight, m), np.full(m * big_n, 2.0 * self.qp.weights.r)]
        )
        x = solve_box_qp(
            sp.diags(hessian, format="csc"),
            np.concatenate([dual_e.ravel(), linear_u.ravel()]),
            np.concatenate([np.full(m * big_n, -np.inf), np.full(m * big_n, self.lower)]),
            np.concatenate([np.full(m * big_n, np.inf), np.full(m * big_n, self.upper)]),
        )
        errors[:] = x[: m * big_n].reshape(m, big_n)
        inputs[:] = x[m * big_n :].reshape(m, big_n)
        previous = self._previous_errors  # e_{i−1}, e_0 = 0
        previous[:, 0] = 0.0
        previous[:, 1:] = errors[:, :-1]
        return errors, inputs

    def gradient(
        self,
        prices: np.ndarray,
        out: np.ndarray,
        previous: np.ndarray | None = None,
        step: float = 0.0,
    ) -> np.ndarray:
        """∇g_j = (F x − z)_j of the last local minimum into the own rows of ``out``: line 8.

        ``prices`` are the λ that minimum was for and ``out`` the tile's gradient (tile
        nodes, N each). The same pass over the own rows forms each held region's part of
        the BB step (eq. 19) and the stopping test, returned: one row (Δgᵀ Δλ, ‖Δg‖², ‖g‖²,
        ‖λ‖²) per region, in region order. ``previous`` is the tile's gradient of the last
        iteration and ``step`` the γ that moved λ with it, so that Δλ = γ^{s−1} ∇g^{s−1}
        (line 10) needs no copy of the last λ; None in a layer's first iteration, which
        has no differences.
        """
        predicted = self.operator.forward(self._previous_errors, self.inputs, overwrite=True)
        first = previous is None
        sums = np.empty((self._region_starts.size - 1, 4))
        _kernels.gradient_and_sums(
            self.errors, predicted, self._z_by_region, prices, self._tile_rows,
            self._region_starts, out if previous is None else previous, step, first, out, sums,
        )  # fmt: skip
        return sums

    def scaled_gradient(
        self,
        prices: np.ndarray,
        gradient: np.ndarray,
        direction: np.ndarray,
        base_gradient: np.ndarray,
        base_direction: np.ndarray,
        base_step: float,
        first: bool,
        node: bool,
    ) -> np.ndarray:
        """Line 8 with the scaled step's direction d = P⁻¹ ∇g and the partial sums of its
        rule (:class:`~inkjet.mpc.price_step.SafeguardedStep`), one row per region.

        ∇g goes to ``gradient`` (own nodes in the sums' row order) and d to the own rows of
        ``direction`` (the tile's). ``node``: P is each own node's lane block, its share of
        the dual Hessian ½ F H_A⁻¹ Fᵀ over the N horizon steps, from the horizon's coupling
        e_i − 𝒜 e_{i−1} (𝒜 taken as ρ = :data:`NODE_BLOCK_FACTOR` times its row sums, which
        are 1: flow keeps the liquid), the weights, and ℬℬᵀ/R (as ρ (ℬℬᵀ1)_k / R) where the
        local minimum leaves u_i inside the box; else P = I. Where an input is clipped the
        dual's curvature is the horizon's coupling alone, small for prices smooth along the
        horizon (0.04 at N = 5 on the T-shape, where the free nodes' reaches 6.8), which is
        what slows the unscaled step. The base is the last accepted prices: their gradient
        (``base_gradient``), direction and step; ``first``: none yet.
        """
        predicted = self.operator.forward(self._previous_errors, self.inputs, overwrite=True)
        sums = np.empty((self._region_starts.size - 1, 7))
        curvature = self._node_curvature if node else np.empty(0)
        _kernels.scaled_gradient_and_sums(
            self.errors, predicted, self._z_by_region, prices, self.inputs, self.c_u,
            self._tile_rows, self._region_starts, node, curvature, self.error_weight,
            self.qp.weights.r, NODE_BLOCK_FACTOR, self.lower, self.upper,
            base_gradient, base_direction, base_step, first, gradient, direction, sums,
        )  # fmt: skip
        return sums

    def nesterov_gradient(
        self, prices: np.ndarray, iterate: np.ndarray, direction: np.ndarray
    ) -> np.ndarray:
        """Line 8 at Nesterov's extrapolated prices y (``prices``): d = D⁻¹ ∇g into the own
        rows of ``direction`` and the partial sums of :class:`~inkjet.mpc.price_step.NesterovStep`
        against the iterate λ (``iterate``), one row per region."""
        predicted = self.operator.forward(self._previous_errors, self.inputs, overwrite=True)
        sums = np.empty((self._region_starts.size - 1, 4))
        _kernels.nesterov_gradient_and_sums(
            self.errors, predicted, self._z_by_region, prices, iterate, self._nesterov_scale,
            self._tile_rows, self._region_starts, direction, sums,
        )  # fmt: skip
        return sums

    def extrapolate(
        self, prices: np.ndarray, iterate: np.ndarray, step: float, momentum: float,
        direction: np.ndarray,
    ) -> None:  # fmt: skip
        """Nesterov's line 10 on the tile: λ ← y + γ d, y ← λ + β (λ − λ_before), in place,
        and the new y where the next :meth:`local_minimum` (with ``staged``) sweeps it."""
        _kernels.extrapolate(prices, iterate, direction, step, momentum, self._moved)

    @cached_property
    def _node_curvature(self) -> np.ndarray:
        """(ℬℬᵀ1)_k on the own nodes in the sums' row order (an adjoint and a forward sweep):
        the input part of node k's dual curvature, per unit of 1/R, where its inputs are free."""
        ones = np.ones((self.tile.n, 1))
        _, pushed = self.operator.adjoint(ones)
        curvature = self.operator.forward(np.zeros_like(ones), pushed)
        return np.ascontiguousarray(curvature[self._tile_rows, 0])

    @cached_property
    def _nesterov_scale(self) -> np.ndarray:
        """D⁻¹ on the own nodes (sums' row order, N lanes), Giselsson et al.'s diagonal metric
        D = ½ diag(|F| H⁻¹ |F|ᵀ 1).

        The absolute row sums of ½ F H⁻¹ Fᵀ, which no entry's signs cancel in (𝒜 and ℬ are
        non-negative); a symmetric matrix lies below the diagonal of its absolute row sums,
        and fewer free inputs only lower the dual Hessian ½ F H_A⁻¹ Fᵀ, so a unit step in D
        never overshoots. |F|ᵀ 1 is 1 + 𝒜ᵀ1 for e_1 … e_{N−1}, 1 for e_N and ℬᵀ1 for the
        inputs: one adjoint sweep; |F| of it scaled by H⁻¹ one forward sweep.
        """
        big_n = self.qp.horizon
        moved, pushed = self.operator.adjoint(np.ones((self.tile.n, big_n)))
        errors = np.ones((self.tile.n, big_n))
        errors[:, :-1] += moved[:, 1:]  # e_i sits in row i (I) and row i + 1 (−𝒜)
        errors /= self.error_weight
        previous = np.zeros_like(errors)
        previous[:, 1:] = errors[:, :-1]
        rows = errors + self.operator.forward(previous, pushed / self.qp.weights.r)
        return np.ascontiguousarray(2.0 / rows[self._tile_rows])

    def ascend(self, prices: np.ndarray, step: float, gradient: np.ndarray) -> None:
        """λ ← λ + γ ∇g in place on the tile (Alg. 1 line 10), no temporary.

        The same pass copies the new λ where the next :meth:`local_minimum` (with
        ``staged``) sweeps it.
        """
        _kernels.ascend(prices, step, gradient, self._moved)

    def lipschitz_factors(self) -> tuple[float, float, float]:
        """(max column 1-norm, max row 1-norm of F, min of H) over the share's blocks.

        𝒜 and ℬ are non-negative (a stable A_k is), so 1-norms are sums: ℬᵀ1 for the u
        columns, 1 + 𝒜ᵀ1 for e_1 … e_{N−1} (1 for e_N), and 1 + 𝒜1 + ℬ1 for the rows.
        """
        ones, coupled = np.ones((self.tile.n, 1)), self.qp.horizon > 1
        a_cols, b_cols = self.operator.adjoint(ones)
        rows = self.operator.forward(ones if coupled else np.zeros_like(ones), ones)
        own = self.own
        e_cols = 1.0 + (float(a_cols[own].max()) if coupled else 0.0)
        col = max(e_cols, float(b_cols[own].max()))
        row = 1.0 + float(rows[own].max())
        return col, row, min(float(self.error_weight.min()), self.qp.weights.r)


def solve_box_qp(
    hessian: sp.csc_matrix, linear: np.ndarray, lower: np.ndarray, upper: np.ndarray
) -> np.ndarray:
    """min ½ xᵀ Hessian x + linearᵀ x over a box, by piqp (for non-diagonal local Hessians)."""
    solver = piqp.SparseSolver()
    solver.settings.verbose = False
    solver.settings.eps_abs = 1e-10
    solver.settings.eps_rel = 1e-10
    solver.setup(hessian, linear, None, None, None, None, None, lower, upper)
    status = solver.solve()
    if status != piqp.PIQP_SOLVED:
        raise RuntimeError(f"piqp did not solve a local subproblem: {status}")
    return np.asarray(solver.result.x)


def as_slice(indices: np.ndarray) -> slice | np.ndarray:
    """Sorted indices as a slice when they are a contiguous run (views instead of copies)."""
    if indices.size and indices[-1] - indices[0] + 1 == indices.size:
        return slice(int(indices[0]), int(indices[-1]) + 1)
    return indices
