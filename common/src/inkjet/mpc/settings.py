"""Algorithm 1's settings, read from a job's controller section in one place."""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from inkjet.config import ControllerConfig, DualStep, LocalSolver


@dataclass(frozen=True)
class DMPCSettings:
    """When Algorithm 1 stops (line 11, s_max, the deadline), how shares take line 6 and
    how the prices move (lines 9–10)."""

    tolerance: float = 1e-4  # Λ: the relative price change that counts as converged
    max_iterations: int = 500  # s_max
    max_seconds: float | None = None  # a layer's deadline: a printer does not wait
    local_solver: LocalSolver = "closed_form"
    dual_step: DualStep = "scaled-bb"

    @classmethod
    def of(cls, controller: ControllerConfig) -> DMPCSettings:
        """The settings of a job's ``controller`` section."""
        c = controller
        return cls(c.tolerance, c.max_iterations, c.max_seconds, c.local_solver, c.dual_step)

    def deadline(self) -> float | None:
        """The perf_counter time by which a layer's solve begun now must stop, if any."""
        return None if self.max_seconds is None else time.perf_counter() + self.max_seconds
