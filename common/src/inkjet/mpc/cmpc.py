"""Centralized MPC: the whole QP of eqs. (7)–(9) in its sparse form, solved by piqp."""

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


class CentralizedMPC:
    """Solves the full sparse QP with piqp's interior-point method each layer."""

    def __init__(self, problem: MPCProblem, tolerance: float = 1e-8, max_iter: int = 250) -> None:
        self.problem = problem
        self.tolerance = tolerance
        self.max_iter = max_iter

    def solve(self, data: LayerData) -> CMPCResult:
        p = self.problem
        start = time.perf_counter()
        solver = piqp.SparseSolver()
        solver.settings.verbose = False
        solver.settings.eps_abs = self.tolerance
        solver.settings.eps_rel = self.tolerance
        solver.settings.max_iter = self.max_iter
        solver.setup(sp.diags(2.0 * p.h_diag, format="csc"), data.c, sp.csc_matrix(p.F), data.z,
                     None, None, None, p.lower, p.upper)
        status = solver.solve()
        if status != piqp.PIQP_SOLVED:
            raise SolverError(f"piqp did not solve the centralized QP: {status}")
        x = np.asarray(solver.result.x)
        return CMPCResult(x=x, u=np.clip(p.first_input(x), p.v_min, p.v_max),
                          objective=p.objective(x, data), iterations=int(solver.result.info.iter),
                          seconds=time.perf_counter() - start)
