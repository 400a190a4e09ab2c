"""The coordinator's arithmetic in Algorithm 1: the price step (line 9) and the stop test (line 11).

Every rule needs only global scalars: each share sends per region a row of partial sums,
which the coordinator adds in region order (:func:`add_by_region`) and turns into a
:class:`Step` — γ^s and what goes with it — and the relative price change of line 11.
``controller.dual_step`` picks the rule (:func:`step_rule`); the share's side of each, what
it keeps and sums, is :mod:`inkjet.mpc.iterates`.

* ``bb`` — :class:`PriceStep`, the paper's Barzilai–Borwein step (eq. 19).
* ``nonmonotone-bb`` — :class:`SafeguardedStep` without a metric: eq. (19) whose trial
  points must pass the non-monotone test of Grippo, Lampariello and Lucidi (1986), as in
  Raydan's global BB method (SIAM J. Optim. 7, 1997); a refused point is tried again
  closer, and that round counts as an iteration.
* ``scaled-bb`` — :class:`SafeguardedStep` in each node's lane metric: the direction
  d = P⁻¹ ∇g with P the dual Hessian's block of each node over its N horizon steps
  (:meth:`inkjet.mpc.share.Share.scaled_gradient`), the BB ratio and the safeguard in that
  metric — the scaled gradient method of Bonettini, Zanella and Zanni (Inverse Problems
  25, 2009). At N = 1 there is no horizon to couple, and it is ``nonmonotone-bb``.
* ``nesterov`` — :class:`NesterovStep`: the fast dual gradient method of Giselsson, Doan,
  Keviczky, De Schutter and Rantzer (Automatica 49, 2013) in their diagonal metric, with
  the adaptive restart of O'Donoghue and Candès (Found. Comput. Math. 15, 2015).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, ClassVar, Protocol

import numpy as np

from inkjet import _kernels

if TYPE_CHECKING:  # the runtime's links read Step without the job model
    from inkjet.config import DualStep


@dataclass(frozen=True)
class Step:
    """What the coordinator tells the shares after iteration s (the step message).

    The shares' prices move by ``gamma`` along their direction; ``momentum`` is Nesterov's
    β in y^{s+1} = λ^{s+1} + β (λ^{s+1} − λ^s); ``retry``: the non-monotone test refused
    the trial prices, so the next ones are the last accepted prices plus ``gamma`` times
    their direction.
    """

    gamma: float
    momentum: float = 0.0
    retry: bool = False


@dataclass(frozen=True)
class Decision:
    """A rule's answer to one iteration's sums: the step, and line 11's two norms."""

    step: Step
    change: float  # ‖λ^{s+1} − λ^s‖
    norm: float  # ‖λ^s‖
    residual: float  # ‖∇g^s‖, for the records
    accepted: bool = True  # λ^s stands (a refused trial point never ends the solve)


def line_11(change: float, norm: float, tolerance: float) -> bool:
    """‖λ^{s+1} − λ^s‖ / ‖λ^s‖ ≤ Λ; with λ^s = 0, only a zero change."""
    if norm == 0.0:
        return change == 0.0
    return change <= tolerance * norm


def add_by_region(by_region: np.ndarray) -> np.ndarray:
    """The global sums from each region's (one row each), added in region order.

    Every region's own sums are computed the same way whichever share holds it, and this
    order does not depend on the shares either, so γ and the stopping test are the same
    for every assignment (to the last bit, where the regions' values are).
    """
    by_region = np.asarray(by_region, dtype=float)
    total = np.empty(by_region.shape[1])
    _kernels.column_sums(by_region, total)  # row after row: a tray has thousands of regions
    return total


class StepRule(Protocol):
    columns: ClassVar[int]
    """Partial sums per region a share sends for this rule."""

    def decide(self, sums: np.ndarray, first: bool) -> Decision:
        """The step after an iteration whose global sums are ``sums``."""
        ...


@dataclass(frozen=True)
class PartialSums:
    """A share's contribution to the global scalars of one iteration of eq. (19)."""

    dg_dlam: float  # (∇g_j^s − ∇g_j^{s−1})ᵀ (λ_j^s − λ_j^{s−1})
    dg_dg: float  # ‖∇g_j^s − ∇g_j^{s−1}‖²
    grad_sq: float  # ‖∇g_j^s‖²
    price_sq: float  # ‖λ_j^s‖²

    @classmethod
    def from_array(cls, values: np.ndarray) -> PartialSums:
        return cls(*(float(v) for v in values))


@dataclass
class PriceStep:
    """The paper's step: Barzilai–Borwein (eq. 19) along ∇g, line 11 on γ ‖∇g‖.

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
    columns: ClassVar[int] = 4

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
        return line_11(step * np.sqrt(sums.grad_sq), np.sqrt(sums.price_sq), self.tolerance)

    def decide(self, sums: np.ndarray, first: bool) -> Decision:
        partial = PartialSums.from_array(sums)
        gamma = self.next_step(partial, first)
        residual = float(np.sqrt(partial.grad_sq))
        return Decision(Step(gamma), gamma * residual, float(np.sqrt(partial.price_sq)), residual)

    @staticmethod
    def safe_step_from(factors: list[tuple[float, float, float]]) -> float:
        col = max(f[0] for f in factors)
        row = max(f[1] for f in factors)
        h_min = min(f[2] for f in factors)
        return 2.0 * h_min / (col * row)


@dataclass
class SafeguardedStep:
    """BB (eq. 19) in a metric P, its trial points under a non-monotone test.

    The shares move along d = P⁻¹ ∇g (P = I: ``nonmonotone-bb``; each node's lane block:
    ``scaled-bb``) and send per region (Δgᵀ Δλ, Δgᵀ P⁻¹ Δg, ‖d‖², ‖λ‖², ∇gᵀ d, g(λ), ‖∇g‖²),
    the differences taken from the last accepted prices. A trial point λ⁺ = λ + γ d is
    accepted when g(λ⁺) ≥ min of the last ``memory`` accepted values + σ γ ∇gᵀ d (Grippo,
    Lampariello and Lucidi; maximising the concave dual); else γ shrinks by ``shrink`` and
    the shares try again from λ, until γ reaches its floor. After an accepted point the
    step is the BB ratio in the metric, −Δgᵀ Δλ / (Δgᵀ P⁻¹ Δg) (Bonettini et al.'s scaled
    BB), clamped to [first_step · min_factor, first_step · max_factor], or the last one if
    unusable. ``first_step``: the safe step for P = I, 1 in the lane metric (whose blocks
    are the nodes' own curvature).
    """

    first_step: float
    min_factor: float = 1e-2
    max_factor: float = 1e6
    memory: int = 10  # M: accepted dual values the test looks back on
    sigma: float = 1e-4
    shrink: float = 0.5
    columns: ClassVar[int] = 7
    step: float = field(init=False)
    values: deque[float] = field(init=False)
    base_slope: float = field(init=False, default=0.0)  # ∇gᵀ d at the last accepted prices
    base_norm: float = field(init=False, default=0.0)  # ‖d‖ there

    def __post_init__(self) -> None:
        self.step = self.first_step
        self.values = deque(maxlen=self.memory)

    def decide(self, sums: np.ndarray, first: bool) -> Decision:
        dg_dlam, dg_dg, dir_sq, price_sq, slope, value, grad_sq = (float(v) for v in sums)
        norm, residual = float(np.sqrt(price_sq)), float(np.sqrt(grad_sq))
        floor = self.first_step * self.min_factor
        if not first and self.step > floor and self._refused(value):
            tried, self.step = self.step, max(self.step * self.shrink, floor)
            change = (tried - self.step) * self.base_norm
            return Decision(Step(self.step, retry=True), change, norm, residual, accepted=False)
        if not first and dg_dg > 0 and dg_dlam < 0 and np.isfinite(-dg_dlam / dg_dg):
            self.step = float(np.clip(-dg_dlam / dg_dg, floor, self.first_step * self.max_factor))
        self.values.append(value)
        self.base_slope, self.base_norm = slope, float(np.sqrt(dir_sq))
        return Decision(Step(self.step), self.step * self.base_norm, norm, residual)

    def _refused(self, value: float) -> bool:
        """The non-monotone test fails at the trial point whose dual value is ``value``."""
        return value < min(self.values) + self.sigma * self.step * self.base_slope


@dataclass
class NesterovStep:
    """Nesterov's fast gradient on the dual with adaptive restart.

    The shares move by a unit step in Giselsson et al.'s diagonal metric D = ½ diag(|F| H⁻¹
    |F|ᵀ 1), which bounds the dual Hessian ½ F H_A⁻¹ Fᵀ for every set of free inputs, so
    λ^{s+1} = y^s + D⁻¹ ∇g(y^s) cannot overshoot; then y^{s+1} = λ^{s+1} + β (λ^{s+1} − λ^s)
    with β = (t_s − 1) / t_{s+1}, t_{s+1} = (1 + √(1 + 4 t_s²)) / 2. They send per region
    (‖λ^{s+1} − λ^s‖², ∇g(y^s)ᵀ (λ^{s+1} − λ^s), ‖λ^s‖², ‖∇g‖²); when the momentum runs
    against the gradient (the second sum below 0), t restarts at 1 (O'Donoghue and
    Candès' gradient scheme).
    """

    columns: ClassVar[int] = 4
    t: float = field(init=False, default=1.0)

    def decide(self, sums: np.ndarray, first: bool) -> Decision:
        change_sq, slope, price_sq, grad_sq = (float(v) for v in sums)
        if not first and slope < 0.0:  # restart: no momentum, t from 1 again
            self.t, momentum = 1.0, 0.0
        else:
            t = float((1.0 + np.sqrt(1.0 + 4.0 * self.t * self.t)) / 2.0)
            momentum = (self.t - 1.0) / t
            self.t = t
        return Decision(
            Step(1.0, momentum), float(np.sqrt(change_sq)), float(np.sqrt(price_sq)),
            float(np.sqrt(grad_sq)),
        )  # fmt: skip


SUMS_COLUMNS: dict[DualStep, int] = {
    "bb": PriceStep.columns,
    "nonmonotone-bb": SafeguardedStep.columns,
    "scaled-bb": SafeguardedStep.columns,
    "nesterov": NesterovStep.columns,
}
"""Partial sums per region each rule reads: the width of a share's sums message."""


def lane_metric(dual_step: DualStep, horizon: int) -> bool:
    """Whether the shares scale ∇g by each node's lane block: ``scaled-bb`` with N > 1.

    At N = 1 a node has no horizon to couple, and ``scaled-bb`` is ``nonmonotone-bb``.
    """
    return dual_step == "scaled-bb" and horizon > 1


def step_rule(dual_step: DualStep, safe_step: float, tolerance: float, horizon: int) -> StepRule:
    """The coordinator's rule for ``controller.dual_step`` at horizon N."""
    if dual_step == "bb":
        return PriceStep(safe_step, tolerance)
    if dual_step == "nesterov":
        return NesterovStep()
    return SafeguardedStep(1.0 if lane_metric(dual_step, horizon) else safe_step)
