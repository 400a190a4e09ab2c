"""Distributed MPC by dual decomposition with Barzilai–Borwein price steps (paper §IV-C, Alg. 1).

The work is split so that a region's step needs only its own data, its neighbours' halo
values and a few global scalars — the same code runs in one process here and across
processes in the distributed runtime:

* :class:`RegionStep` — region j's share of one layer: the local minimisation of L_j (Alg. 1
  line 6), its block of the dual gradient ∇g = F x − z (line 8), its price update (line 10)
  and the partial sums the global step size and stopping test need.
* :class:`PriceStep` — the coordinator's share: the Barzilai–Borwein step size (eq. 19),
  safeguarded, and the relative price change test (line 11), from the regions' partial sums.
* :class:`DistributedMPC` — the in-process driver that runs Algorithm 1 over all regions.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import piqp
import scipy.sparse as sp

from inkjet.mpc.problem import LayerData, MPCProblem
from inkjet.regions import Region

LocalSolver = Literal["closed_form", "piqp"]


@dataclass(frozen=True)
class PartialSums:
    """Region j's contribution to the global scalars of one iteration."""

    dg_dlam: float  # (∇g_j^s − ∇g_j^{s−1})ᵀ (λ_j^s − λ_j^{s−1})
    dg_dg: float  # ‖∇g_j^s − ∇g_j^{s−1}‖²
    grad_sq: float  # ‖∇g_j^s‖²
    price_sq: float  # ‖λ_j^s‖²

    def __add__(self, other: PartialSums) -> PartialSums:
        return PartialSums(
            self.dg_dlam + other.dg_dlam,
            self.dg_dg + other.dg_dg,
            self.grad_sq + other.grad_sq,
            self.price_sq + other.price_sq,
        )

    def as_array(self) -> np.ndarray:
        return np.array([self.dg_dlam, self.dg_dg, self.grad_sq, self.price_sq])

    @classmethod
    def from_array(cls, values: np.ndarray) -> PartialSums:
        return cls(*(float(v) for v in values))


ZERO_SUMS = PartialSums(0.0, 0.0, 0.0, 0.0)


@dataclass
class RegionStep:
    """Region j's data for Algorithm 1 and its three local operations.

    Index sets are global positions: ``columns`` in x and ``rows`` in λ are the region's own;
    ``price_halo`` are the λ entries its local problem reads (its own and its neighbours'),
    ``primal_halo`` the x entries its block of the gradient reads.
    """

    region: Region
    columns: np.ndarray
    rows: np.ndarray
    price_halo: np.ndarray
    primal_halo: np.ndarray
    f_columns_t: sp.csr_matrix  # F[price_halo, columns]ᵀ
    f_rows: sp.csr_matrix  # F[rows, primal_halo]
    h_diag: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    solver: LocalSolver = "closed_form"
    c: np.ndarray = field(init=False, repr=False)
    z: np.ndarray = field(init=False, repr=False)
    _previous: tuple[np.ndarray, np.ndarray] | None = field(default=None, init=False, repr=False)

    @classmethod
    def build(
        cls, problem: MPCProblem, region: Region, solver: LocalSolver = "closed_form"
    ) -> RegionStep:
        n, big_n = problem.n, problem.horizon
        blocks = np.arange(2 * big_n)[:, None] * n
        columns = (blocks + region.nodes[None, :]).ravel()
        rows = (np.arange(big_n)[:, None] * n + region.nodes[None, :]).ravel()
        f_cols = sp.csc_matrix(problem.F[:, columns])
        price_halo = np.unique(f_cols.indices)
        f_rows = sp.csr_matrix(problem.F[rows, :])
        primal_halo = np.unique(f_rows.indices)
        return cls(
            region=region,
            columns=columns,
            rows=rows,
            price_halo=price_halo,
            primal_halo=primal_halo,
            f_columns_t=sp.csr_matrix(f_cols[price_halo, :].T),
            f_rows=sp.csr_matrix(f_rows[:, primal_halo]),
            h_diag=problem.h_diag[columns],
            lower=problem.lower[columns],
            upper=problem.upper[columns],
            solver=solver,
        )

    def start_layer(self, data: LayerData) -> None:
        """Take this layer's z_j and c_j and forget the previous layer's iterates."""
        self.c = data.c[self.columns]
        self.z = data.z[self.rows]
        self._previous = None

    def local_minimum(self, halo_prices: np.ndarray) -> np.ndarray:
        """x_j = argmin x_jᵀ H_j x_j + x_jᵀ (c_j + Σ_p F_pjᵀ λ_p) s.t. lower ≤ x_j ≤ upper."""
        linear = self.c + self.f_columns_t @ halo_prices
        if self.solver == "closed_form":
            # H_j diagonal and a box: the minimiser is the clipped stationary point.
            return np.clip(-linear / (2.0 * self.h_diag), self.lower, self.upper)
        return solve_box_qp(
            sp.diags(2.0 * self.h_diag, format="csc"), linear, self.lower, self.upper
        )

    def gradient(self, halo_primal: np.ndarray) -> np.ndarray:
        """∇g_j = Σ_p F_jp x_p − z_j, region j's block of the dual gradient."""
        return self.f_rows @ halo_primal - self.z

    def partial_sums(self, gradient: np.ndarray, prices: np.ndarray) -> PartialSums:
        """The region's share of the BB step (eq. 19) and the stopping test, then remember."""
        grad_sq, price_sq = float(gradient @ gradient), float(prices @ prices)
        if self._previous is None:
            sums = PartialSums(0.0, 0.0, grad_sq, price_sq)
        else:
            d_grad, d_price = gradient - self._previous[0], prices - self._previous[1]
            sums = PartialSums(float(d_grad @ d_price), float(d_grad @ d_grad), grad_sq, price_sq)
        self._previous = (gradient, prices)
        return sums

    def lipschitz_factors(self) -> tuple[float, float, float]:
        """(max column 1-norm, max row 1-norm of F, min of H) over this region's blocks."""
        col_norm = float(abs(self.f_columns_t).sum(axis=1).max())
        row_norm = float(abs(self.f_rows).sum(axis=1).max())
        return col_norm, row_norm, float(self.h_diag.min())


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


@dataclass
class PriceStep:
    """The coordinator's part of Algorithm 1: BB step size (eq. 19) and the stopping test.

    The BB ratio is used when it is positive and finite, clamped to
    [safe_step · min_factor, safe_step · max_factor]; otherwise the previous step is kept
    (the first iteration uses ``safe_step``). ``safe_step = 2 min(H) / (‖F‖₁‖F‖∞)`` is a step
    no larger than 1/Lipschitz of ∇g, so plain gradient ascent with it cannot diverge.
    """

    safe_step: float
    tolerance: float
    min_factor: float = 1e-2
    max_factor: float = 1e6
    step: float = field(init=False)

    def __post_init__(self) -> None:
        self.step = self.safe_step

    def next_step(self, sums: PartialSums, first: bool) -> float:
        if not first and sums.dg_dg > 0 and sums.dg_dlam < 0:
            bb = -sums.dg_dlam / sums.dg_dg
            if np.isfinite(bb):
                self.step = float(
                    np.clip(bb, self.safe_step * self.min_factor, self.safe_step * self.max_factor)
                )
        return self.step

    def converged(self, step: float, sums: PartialSums) -> bool:
        """‖λ^{s+1} − λ^s‖ / ‖λ^s‖ ≤ Λ, with λ^{s+1} − λ^s = γ ∇g^s."""
        if sums.price_sq == 0.0:
            return sums.grad_sq == 0.0
        return step * np.sqrt(sums.grad_sq) <= self.tolerance * np.sqrt(sums.price_sq)

    @staticmethod
    def safe_step_from(factors: list[tuple[float, float, float]]) -> float:
        col = max(f[0] for f in factors)
        row = max(f[1] for f in factors)
        h_min = min(f[2] for f in factors)
        return 2.0 * h_min / (col * row)


@dataclass(frozen=True)
class DMPCResult:
    x: np.ndarray
    u: np.ndarray  # droplet pattern to apply, pL by node
    prices: np.ndarray
    iterations: int
    converged: bool
    seconds: float
    residuals: list[float]


class DistributedMPC:
    """Algorithm 1 over all regions in one process, prices warm-started layer to layer."""

    def __init__(
        self,
        problem: MPCProblem,
        regions: list[Region],
        tolerance: float = 1e-4,
        max_iterations: int = 500,
        solver: LocalSolver = "closed_form",
    ) -> None:
        self.problem = problem
        self.steps = [RegionStep.build(problem, r, solver) for r in regions]
        self.safe_step = PriceStep.safe_step_from([s.lipschitz_factors() for s in self.steps])
        self.tolerance = tolerance
        self.max_iterations = max_iterations
        self.prices = np.zeros(problem.horizon * problem.n)

    def solve(self, data: LayerData) -> DMPCResult:
        start = time.perf_counter()
        prices = self.prices.copy()
        x = np.zeros(self.problem.n_variables)
        price_step = PriceStep(self.safe_step, self.tolerance)
        for step in self.steps:
            step.start_layer(data)
        residuals: list[float] = []
        converged = False
        iteration = 0
        for iteration in range(1, self.max_iterations + 1):
            for step in self.steps:
                x[step.columns] = step.local_minimum(prices[step.price_halo])
            gradients = [step.gradient(x[step.primal_halo]) for step in self.steps]
            sums = ZERO_SUMS
            for step, grad in zip(self.steps, gradients, strict=True):
                sums = sums + step.partial_sums(grad, prices[step.rows])
            gamma = price_step.next_step(sums, first=iteration == 1)
            residuals.append(float(np.sqrt(sums.grad_sq)))
            for step, grad in zip(self.steps, gradients, strict=True):
                prices[step.rows] += gamma * grad
            if iteration > 1 and price_step.converged(gamma, sums):
                converged = True
                break
        self.prices = prices
        return DMPCResult(
            x=x.copy(),
            u=np.clip(self.problem.first_input(x), self.problem.v_min, self.problem.v_max),
            prices=prices.copy(),
            iterations=iteration,
            converged=converged,
            seconds=time.perf_counter() - start,
            residuals=residuals,
        )
