"""The three ways of choosing a layer's droplet pattern, behind one interface (paper §IV).

* ``ol`` — open loop: the pre-planned pattern, blind to the scans.
* ``cmpc`` — centralized MPC: the whole QP by Clarabel or piqp.
* ``dmpc`` — distributed MPC: Algorithm 1 over the regions, prices warm-started.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from inkjet.assembly import ControlModel
from inkjet.config import ControllerKind
from inkjet.mpc.algorithm import DMPCResult
from inkjet.mpc.cmpc import CentralizedMPC
from inkjet.mpc.dmpc import DistributedMPC


@dataclass(frozen=True)
class LayerPlan:
    """A controller's decision for one layer, and what it cost to reach it."""

    pattern: np.ndarray  # droplet volumes, pL by node, within [v_min, v_max]
    seconds: float
    iterations: int
    converged: bool

    @classmethod
    def of(cls, result: DMPCResult) -> LayerPlan:
        return cls(result.u, result.seconds, result.iterations, result.converged)


class Controller(Protocol):
    def plan(self, measured: np.ndarray, layer: int) -> LayerPlan: ...


@dataclass
class OpenLoop:
    model: ControlModel

    def plan(self, measured: np.ndarray, layer: int) -> LayerPlan:
        return LayerPlan(self.model.open_loop_pattern(layer), 0.0, 0, True)


@dataclass
class Centralized:
    model: ControlModel

    def __post_init__(self) -> None:
        self.mpc = CentralizedMPC(self.model.problem, self.model.job.controller.cmpc_solver)

    def plan(self, measured: np.ndarray, layer: int) -> LayerPlan:
        result = self.mpc.solve(self.model.layer_data(measured, layer))
        return LayerPlan(result.u, result.seconds, result.iterations, True)


@dataclass
class Distributed:
    model: ControlModel

    def __post_init__(self) -> None:
        m, c = self.model, self.model.job.controller
        self.mpc = DistributedMPC(
            m.qp, m.grid, m.regions, m.operator, m.halo_rows, c.tolerance, c.max_iterations,
            c.local_solver, max_seconds=c.max_seconds,
        )  # fmt: skip

    def plan(self, measured: np.ndarray, layer: int) -> LayerPlan:
        m = self.model
        inputs = (measured, m.references(layer), m.input_references(layer))
        return LayerPlan.of(self.mpc.solve(*inputs))


CONTROLLERS: dict[str, type[OpenLoop] | type[Centralized] | type[Distributed]] = {
    "ol": OpenLoop,
    "cmpc": Centralized,
    "dmpc": Distributed,
}


def make_controller(kind: ControllerKind, model: ControlModel) -> Controller:
    return CONTROLLERS[kind](model)
