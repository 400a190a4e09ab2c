"""Algorithm 1's settings, read from a job's controller section in one place."""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

from inkjet.config import ControllerConfig

if TYPE_CHECKING:
    from inkjet.config import DualStep, LocalSolver

_DEFAULT = ControllerConfig()
"""The controller section's defaults, which are DMPCSettings' too."""


@dataclass(frozen=True)
class DMPCSettings:
    """When Algorithm 1 stops (line 11, s_max, the deadline), how shares take line 6 and
    how the prices move (lines 9–10). The defaults are those of
    :class:`~inkjet.config.ControllerConfig`, so ``DMPCSettings()`` runs as a job would.
    """

    tolerance: float = _DEFAULT.tolerance  # Λ: the relative price change counted as converged
    max_iterations: int = _DEFAULT.max_iterations  # s_max
    max_seconds: float | None = _DEFAULT.max_seconds  # a layer's deadline: printers do not wait
    local_solver: LocalSolver = _DEFAULT.local_solver
    dual_step: DualStep = _DEFAULT.dual_step

    @classmethod
    def of(cls, controller: ControllerConfig) -> DMPCSettings:
        """The settings of a job's ``controller`` section."""
        c = controller
        return cls(c.tolerance, c.max_iterations, c.max_seconds, c.local_solver, c.dual_step)

    def deadline(self) -> float | None:
        """The perf_counter time by which a layer's solve begun now must stop, if any."""
        return None if self.max_seconds is None else time.perf_counter() + self.max_seconds
