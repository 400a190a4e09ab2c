"""Centralized MPC: the whole QP of eqs. (7)–(9), solved by piqp's interior-point method.

Why not piqp's defaults: its ``sparse_ldlt`` backend (AMD ordering, scalar LDLᵀ) is slow on
this QP. Every column of 𝒜 and ℬ reaches about 12 grid rows, so the KKT factor is nearly
dense: ~15 s per factorization at 40 × 40, N = 3, ~90 s at 60 × 60. Eliminating the
equalities (``sparse_ldlt_eq_cond``, ``sparse_ldlt_cond``) is ~5× slower still. The
``sparse_multistage`` backend factors a block-tridiagonal KKT system with dense BLASFEO
kernels, so the QP is handed to it in a shape it can split into narrow blocks:

* N = 1: e_1 = ℬ u_0 + z_1 is substituted, which leaves a box QP in u_0 alone with the
  Hessian 2 (p ℬᵀℬ + r I), banded in node order (11–14× faster at 40² and 60²).
* N > 1: the sparse QP of eqs. (12)–(15) itself, its variables ordered either by horizon
  step (u_0, e_1, u_1, …, e_N: blocks of about 2n) or by node (all steps of node 0, then
  node 1, …: blocks of about 2N times the node span of a column of 𝒜), whichever the
  flop estimate of the block factorization favours (2–5× faster at 40² and 60²).

Both are the same QP, so the objective agrees with the default solve to solver accuracy.
Dense blocks still cost O(n³) time per iteration and O(n²) memory, so large N and n stay
slow: ~1 min at 40², N = 3 and ~20 min with ~10 GB at 60², N = 5.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import piqp
import scipy.sparse as sp

from inkjet.mpc.problem import LayerData, MPCProblem


class SolverError(RuntimeError):
    """The QP solver did not reach a solution."""


@dataclass(frozen=True)
class CMPCResult:
    x: np.ndarray
    u: np.ndarray  # droplet pattern to apply, pL by node
    objective: float
    iterations: int
    seconds: float


def stage_order(problem: MPCProblem) -> np.ndarray:
    """Positions in x of u_0, e_1, u_1, e_2, …, u_{N−1}, e_N: the horizon's stage order."""
    index = np.arange(problem.n_variables)
    stages = [
        index[block]
        for i in range(problem.horizon)
        for block in (problem.u_index(i), problem.e_index(i + 1))
    ]
    return np.concatenate(stages)


def node_order(problem: MPCProblem) -> np.ndarray:
    """Stage order per node: u_0, e_1, …, e_N of node 0, then of node 1, and so on."""
    return stage_order(problem).reshape(2 * problem.horizon, problem.n).T.ravel()


def multistage_order(problem: MPCProblem) -> np.ndarray:
    """The cheaper of stage and node order for ``sparse_multistage`` (N > 1).

    Factoring dense blocks of width b costs about b³ flops each. Stage order gives blocks of
    n, 2n, …, 2n, n; node order gives 2Nn / b blocks of b ≈ 2N s, with s the node span of
    𝒜's and ℬ's columns (how far apart in node index an input and the errors it moves lie).
    At 40², N = 3 stage order wins (50 s against 95 s), at 60², N = 3 node order (460 s
    against 800 s).
    """
    n, big_n = problem.n, problem.horizon
    coupled = (abs(problem.A) + abs(problem.B)).tocoo()
    span = int(np.ptp(coupled.row - coupled.col)) + 1
    stage_flops = (8 * big_n - 6) * n**3  # blocks n, 2n, …, 2n, n
    node_flops = 2 * big_n * n * (2 * big_n * span) ** 2
    return node_order(problem) if node_flops < stage_flops else stage_order(problem)


class CentralizedMPC:
    """Solves the layer QP with piqp each layer.

    piqp is set up on the first solve (settings are read then); later layers only update
    the linear cost and the right-hand side, since the matrices stay the same.
    """

    def __init__(self, problem: MPCProblem, tolerance: float = 1e-8, max_iter: int = 250) -> None:
        self.problem = problem
        self.tolerance = tolerance
        self.max_iter = max_iter
        self._solver: piqp.SparseSolver | None = None
        p = problem
        if p.horizon == 1:
            u = p.u_index(0)
            self._order = np.arange(u.start, u.stop)
            b = p.B.tocsc()
            self._hessian = sp.triu(2.0 * (p.weights.p * (b.T @ b) + sp.diags(p.h_diag[u])))
        else:
            self._order = multistage_order(p)
            self._hessian = sp.diags(2.0 * p.h_diag[self._order])
            self._dynamics = sp.csc_matrix(p.F[:, self._order])

    def _qp_vectors(self, data: LayerData) -> tuple[np.ndarray, np.ndarray | None]:
        """Linear cost and equality right-hand side of the QP piqp solves."""
        p = self.problem
        if p.horizon == 1:  # e_1 = ℬ u + z_1: p ‖e_1‖² contributes 2 p ℬᵀ z_1 to the linear cost
            return 2.0 * p.weights.p * (p.B.T @ data.z) + data.c[self._order], None
        return data.c[self._order], data.z

    def _setup(self, c: np.ndarray, b: np.ndarray | None) -> piqp.SparseSolver:
        p = self.problem
        solver = piqp.SparseSolver()
        solver.settings.verbose = False
        solver.settings.eps_abs = self.tolerance
        solver.settings.eps_rel = self.tolerance
        solver.settings.max_iter = self.max_iter
        solver.settings.kkt_solver = piqp.KKTSolver.sparse_multistage
        # The scaling depends on the matrices only, which stay; c and z change per layer.
        solver.settings.preconditioner_reuse_on_update = True
        dynamics = None if p.horizon == 1 else self._dynamics
        lower, upper = p.lower[self._order], p.upper[self._order]
        solver.setup(sp.csc_matrix(self._hessian), c, dynamics, b, None, None, None, lower, upper)
        return solver

    def solve(self, data: LayerData) -> CMPCResult:
        p = self.problem
        start = time.perf_counter()
        c, b = self._qp_vectors(data)
        if self._solver is None:
            self._solver = self._setup(c, b)
        else:
            self._solver.update(c=c, b=b)
        status = self._solver.solve()
        if status != piqp.PIQP_SOLVED:
            raise SolverError(f"piqp did not solve the centralized QP: {status}")
        solution = np.asarray(self._solver.result.x)
        if p.horizon == 1:
            x = p.states_from_inputs(solution[None, :], data)
        else:
            x = np.empty(p.n_variables)
            x[self._order] = solution
        return CMPCResult(
            x=x,
            u=np.clip(p.first_input(x), p.v_min, p.v_max),
            objective=p.objective(x, data),
            iterations=int(self._solver.result.info.iter),
            seconds=time.perf_counter() - start,
        )
