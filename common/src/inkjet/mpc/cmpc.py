"""Centralized MPC: the whole QP of eqs. (7)–(9), by an interior-point method.

Two backends solve it, and give the same optimum (tests/test_mpc.py):

* **Clarabel** (the default for N > 1): the sparse QP of eqs. (12)–(15) as it is, the
  dynamics F x = z as a zero cone and the input box as two nonnegative cones, factored by
  its supernodal LDLᵀ (``faer``; the default ``qdldl`` is 10 × slower here: 201 s against
  19 s at 40², N = 5, where piqp takes about 600 s). 117 s at 60², N = 5.
* **piqp** (the default for N = 1), set up as below.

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
slow with piqp: ~1 min at 40², N = 3 and ~20 min with ~10 GB at 60², N = 5.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TYPE_CHECKING, NamedTuple, Protocol

import clarabel
import numpy as np
import piqp
import scipy.sparse as sp

from inkjet.mpc.problem import LayerData, LayerInputs, MPCProblem
from inkjet.mpc.result import MPCResult

if TYPE_CHECKING:
    from inkjet.config import CMPCSolver


class SolverError(RuntimeError):
    """The QP solver did not reach a solution."""


def default_solver(horizon: int) -> CMPCSolver:
    """The backend measured faster here: piqp's banded box QP for N = 1, else Clarabel."""
    return "piqp" if horizon == 1 else "clarabel"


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


class Solution(NamedTuple):
    """A backend's answer, in its solver's own terms."""

    x: np.ndarray  # in the problem's variable order
    iterations: int
    status: str  # the solver's status, by its name
    solved: bool  # the status is the solver's "solved"


class Backend(Protocol):
    """One way of solving the layer QP; kept between layers, whose matrices are the same."""

    label: str  # the solver's name in messages

    def solve(self, data: LayerData) -> Solution: ...


class CentralizedMPC:
    """Solves the layer QP each layer with ``solver`` (default :func:`default_solver`)."""

    def __init__(
        self,
        problem: MPCProblem,
        solver: CMPCSolver | None = None,
        tolerance: float = 1e-8,
        max_iter: int = 250,
    ) -> None:
        self.problem = problem
        self.solver_name: CMPCSolver = solver or default_solver(problem.horizon)
        backends: dict[CMPCSolver, Callable[[MPCProblem, float, int], Backend]] = {
            "piqp": PiqpBackend,
            "clarabel": ClarabelBackend,
        }
        self.backend: Backend = backends[self.solver_name](problem, tolerance, max_iter)

    def solve(self, inputs: LayerInputs) -> MPCResult:
        """One layer: z and c from the explicit 𝒜 (eq. 12), then the whole QP at once."""
        p = self.problem
        data = p.layer_data(inputs)
        start = time.perf_counter()
        solution = self.backend.solve(data)
        if not solution.solved:
            label = self.backend.label
            raise SolverError(f"{label} did not solve the centralized QP: {solution.status}")
        return MPCResult(
            u=np.clip(p.first_input(solution.x), p.v_min, p.v_max),
            status=solution.status,
            converged=solution.solved,
            iterations=solution.iterations,
            seconds=time.perf_counter() - start,
            objective=p.objective(solution.x, data),
            x=solution.x,
        )


class ClarabelBackend:
    """min ½ xᵀ(2H)x + cᵀx  s.t.  F x = z (zero cone), u ≤ u_max, −u ≤ −u_min (≥ 0 cones).

    Set up on the first solve; later layers update only c and z.
    """

    label = "Clarabel"

    def __init__(self, problem: MPCProblem, tolerance: float, max_iter: int) -> None:
        p = self.problem = problem
        m, n_u = p.F.shape[0], p.horizon * p.n
        inputs = sp.hstack([sp.csr_matrix((n_u, p.n_variables - n_u)), sp.identity(n_u)])
        self._constraints = sp.vstack([p.F, inputs, -inputs], format="csc")
        m_u = slice(p.n_variables - n_u, p.n_variables)
        self._box = np.concatenate([p.upper[m_u], -p.lower[m_u]])
        self._cones = [clarabel.ZeroConeT(m), clarabel.NonnegativeConeT(2 * n_u)]
        self._hessian = sp.diags(2.0 * p.h_diag, format="csc")
        settings = clarabel.DefaultSettings()
        settings.verbose = False
        settings.max_iter = max_iter
        settings.tol_gap_abs = settings.tol_gap_rel = settings.tol_feas = tolerance
        settings.direct_solve_method = "faer"  # supernodal: the factor is nearly dense
        settings.max_threads = 1  # two threads were slower here, and cells run side by side
        self._settings = settings
        self._solver: clarabel.DefaultSolver | None = None

    def solve(self, data: LayerData) -> Solution:
        b = np.concatenate([data.z, self._box])
        if self._solver is None:
            self._solver = clarabel.DefaultSolver(
                self._hessian, data.c, self._constraints, b, self._cones, self._settings
            )
        else:
            self._solver.update(q=data.c, b=b)
        result = self._solver.solve()
        solved = result.status == clarabel.SolverStatus.Solved
        return Solution(np.asarray(result.x), int(result.iterations), str(result.status), solved)


class PiqpBackend:
    """piqp's multistage KKT solver on the QP in a block-friendly order (module docstring).

    piqp is set up on the first solve (settings are read then); later layers only update
    the linear cost and the right-hand side, since the matrices stay the same.
    """

    label = "piqp"

    def __init__(self, problem: MPCProblem, tolerance: float, max_iter: int) -> None:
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

    def solve(self, data: LayerData) -> Solution:
        p = self.problem
        c, b = self._qp_vectors(data)
        if self._solver is None:
            self._solver = self._setup(c, b)
        else:
            self._solver.update(c=c, b=b)
        status = self._solver.solve()
        iterations = int(self._solver.result.info.iter)
        if status != piqp.PIQP_SOLVED:
            return Solution(np.empty(0), iterations, status.name, False)
        solution = np.asarray(self._solver.result.x)
        if p.horizon == 1:
            x = p.states_from_inputs(solution[None, :], data)
        else:
            x = np.empty(p.n_variables)
            x[self._order] = solution
        return Solution(x, iterations, status.name, True)
