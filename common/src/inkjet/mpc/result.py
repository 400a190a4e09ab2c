"""What one layer's MPC solve returns: one type for CMPC and DMPC, in one process or not.

A controller's :class:`~inkjet.printing.controllers.LayerPlan` is read off it unchanged, so nothing
about a solve (its convergence least of all) is made up on the way to the records.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

StopReason = Literal["converged", "iteration limit", "deadline"]
"""Why Algorithm 1 stopped: line 11's test, s_max, or the layer's deadline."""


@dataclass(frozen=True, kw_only=True)
class MPCResult:
    """One layer's solve: the pattern to print, how the solver ended, and what it cost."""

    u: np.ndarray  # droplet pattern to apply, pL by node, within [v_min, v_max]
    status: str  # the solver's own word: Clarabel's or piqp's status, or why DMPC stopped
    converged: bool
    iterations: int
    seconds: float  # CMPC: the solver's call; DMPC: from the starts to the last final values
    objective: float | None = None  # the QP's cost at x; DMPC's x meets F x = z only in the limit
    x: np.ndarray | None = None  # stacked [e_1 … e_N, u_0 … u_{N−1}] (in one process)


@dataclass(frozen=True, kw_only=True)
class DMPCResult(MPCResult):
    """Algorithm 1's solve, with what the next layer and the logs need from it."""

    status: StopReason  # why Algorithm 1 stopped
    prices: np.ndarray  # λ by node and horizon step (n, N): the next layer's warm start
    residuals: list[float]  # ‖∇g^s‖ per iteration
    price_changes: list[float] = field(default_factory=list)
    """‖λ^{s+1} − λ^s‖ = γ^s ‖∇g^s‖ per iteration, the convergence a viewer plots."""
    restarts: int = 0  # solves begun again after a worker was lost (cluster only)
