"""The ways of choosing a layer's droplet pattern, behind one interface (paper §IV).

* ``ol`` — open loop: the pre-planned pattern, blind to the scans.
* ``cmpc`` — centralized MPC: the whole QP by Clarabel or piqp.
* ``dmpc`` — distributed MPC: Algorithm 1 over the regions, prices warm-started.
* ``custom`` — a class of the user's, named by ``controller.class`` (docs/controllers.md).

A controller is built once per print from the job's :class:`ControlModel` and asked for
each layer's pattern with :meth:`Controller.plan`; the closed loop, the plant, the records
and the figures are the same whichever it is.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from inkjet.config import ConfigError, ControllerConfig, ControllerKind
from inkjet.mpc.cmpc import CentralizedMPC
from inkjet.mpc.dmpc import DistributedMPC
from inkjet.mpc.job_model import ControlModel
from inkjet.mpc.problem import LayerInputs
from inkjet.mpc.result import MPCResult


@dataclass(frozen=True)
class LayerPlan:
    """A controller's decision for one layer, and what it cost to reach it."""

    pattern: np.ndarray  # droplet volumes, pL by node, within [v_min, v_max]
    seconds: float
    iterations: int
    converged: bool

    @classmethod
    def of(cls, result: MPCResult) -> LayerPlan:
        return cls(result.u, result.seconds, result.iterations, result.converged)


class Controller(Protocol):
    """Plans every layer of one print; built as ``Controller(model)``."""

    def plan(self, measured: np.ndarray, layer: int) -> LayerPlan:
        """The pattern for printing ``layer`` (0-based) on the ``measured`` heights (mm)."""
        ...


ControllerFactory = Callable[[ControlModel], Controller]


@dataclass
class OpenLoop:
    model: ControlModel

    def plan(self, measured: np.ndarray, layer: int) -> LayerPlan:
        return LayerPlan(self.model.open_loop_pattern(layer), 0.0, 0, True)


class LayerSolver(Protocol):
    def solve(self, inputs: LayerInputs) -> MPCResult: ...


@dataclass
class Predictive:
    """An MPC controller: each layer's QP from the scan, solved by ``mpc``."""

    model: ControlModel
    mpc: LayerSolver

    def plan(self, measured: np.ndarray, layer: int) -> LayerPlan:
        return LayerPlan.of(self.mpc.solve(self.model.layer_inputs(measured, layer)))


def centralized(model: ControlModel) -> Predictive:
    return Predictive(model, CentralizedMPC(model.problem, model.job.controller.cmpc_solver))


def distributed(model: ControlModel) -> Predictive:
    return Predictive(model, DistributedMPC.from_model(model))


BUILT_IN: dict[str, ControllerFactory] = {"ol": OpenLoop, "cmpc": centralized, "dmpc": distributed}


def make_controller(kind: ControllerKind, model: ControlModel) -> Controller:
    if kind == "custom":
        return Checked(custom_class(model.job.controller)(model), model)
    return BUILT_IN[kind](model)


def remodelled(controller: Controller, kind: ControllerKind, model: ControlModel) -> Controller:
    """A controller of ``kind`` planning on ``model`` (refitted while printing) that goes on
    where ``controller`` was: DMPC keeps its prices, the next layer's warm start, as the
    cluster's solver does."""
    fresh = make_controller(kind, model)
    old, new = getattr(controller, "mpc", None), getattr(fresh, "mpc", None)
    if isinstance(old, DistributedMPC) and isinstance(new, DistributedMPC):
        new.warm_start(old.prices)
    return fresh


def custom_class(config: ControllerConfig) -> ControllerFactory:
    """The class ``controller.class`` names; every way it cannot be used is a ConfigError."""
    spec = config.controller_class
    assert spec is not None, "validated: kind custom has a class"
    module_name, _, class_name = spec.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as err:
        raise ConfigError(
            f"controller.class: no module {err.name!r} to import for {spec!r}; the module "
            "must be importable, e.g. its folder on PYTHONPATH"
        ) from None
    except Exception as err:  # the user's module failed while it was imported
        raise ConfigError(
            f"controller.class: importing module {module_name!r} failed: "
            f"{type(err).__name__}: {err}"
        ) from None
    found = getattr(module, class_name, None)
    if found is None:
        raise ConfigError(f"controller.class: module {module_name!r} has no {class_name!r}")
    if not isinstance(found, type) or not callable(getattr(found, "plan", None)):
        raise ConfigError(
            f"controller.class: {spec!r} is not a controller: a class built from the job's "
            "ControlModel, with plan(measured, layer) returning a LayerPlan"
        )
    return found


@dataclass
class Checked:
    """A user's controller whose patterns are checked: the plant prints whatever it gets."""

    controller: Controller
    model: ControlModel

    def plan(self, measured: np.ndarray, layer: int) -> LayerPlan:
        plan = self.controller.plan(measured, layer)
        c, n = self.model.job.controller, self.model.grid.n
        who = f"controller.class {c.controller_class}"
        if not isinstance(plan, LayerPlan):
            raise ValueError(f"{who}: plan() returned a {type(plan).__name__}, not a LayerPlan")
        shape = np.shape(plan.pattern)
        if shape != (n,):
            raise ValueError(f"{who}: layer {layer}'s pattern has shape {shape}, not ({n},)")
        inside = (plan.pattern >= c.v_min_pl) & (plan.pattern <= c.v_max_pl)  # NaN is not
        if not np.all(inside):
            raise ValueError(
                f"{who}: layer {layer}'s pattern leaves [controller.v_min_pl, "
                f"controller.v_max_pl] = [{c.v_min_pl:g}, {c.v_max_pl:g}] pL"
            )
        return plan
