"""The coordinator's arithmetic in Algorithm 1: the BB step (line 9) and the stop test (line 11).

Both need only global scalars: every share sends four partial sums per region
(:class:`PartialSums`), which the coordinator adds in region order (:func:`add_by_region`)
and turns into γ^s by eq. (19) and the relative price change test by :class:`PriceStep`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from inkjet import _kernels


@dataclass(frozen=True)
class PartialSums:
    """A share's contribution to the global scalars of one iteration."""

    dg_dlam: float  # (∇g_j^s − ∇g_j^{s−1})ᵀ (λ_j^s − λ_j^{s−1})
    dg_dg: float  # ‖∇g_j^s − ∇g_j^{s−1}‖²
    grad_sq: float  # ‖∇g_j^s‖²
    price_sq: float  # ‖λ_j^s‖²

    @classmethod
    def from_array(cls, values: np.ndarray) -> PartialSums:
        return cls(*(float(v) for v in values))


def add_by_region(by_region: np.ndarray) -> PartialSums:
    """The global sums from each region's, added in region order.

    Every region's own sums are computed the same way whichever share holds it, and this
    order does not depend on the shares either, so γ and the stopping test are the same
    for every assignment (to the last bit, where the regions' values are).
    """
    by_region = np.asarray(by_region, dtype=float)
    total = np.empty(by_region.shape[1])
    _kernels.column_sums(by_region, total)  # row after row: a tray has thousands of regions
    return PartialSums.from_array(total)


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
