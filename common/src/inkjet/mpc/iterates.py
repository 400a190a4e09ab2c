"""What a share keeps on its tile between iterations for each dual step, and how a step moves it.

:class:`~inkjet.mpc.algorithm.ShareRun` is the same for every ``controller.dual_step``: it
runs line 6 at the tile's prices, asks its iterates for line 8 and the partial sums of the
coordinator's rule (:mod:`inkjet.mpc.price_step`), exports their ``exported`` array to the
shares whose tiles hold its nodes and imports theirs into it, and hands the coordinator's
:class:`~inkjet.mpc.price_step.Step` to :meth:`move` (line 10), or, after the last
iteration, to :meth:`final` for λ^{s+1} on the own nodes. Every array is moved by the same
arithmetic on the same values in every share that holds a node, so a tile's prices are its
neighbours' to the last bit.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from inkjet.mpc.price_step import Step, lane_metric
from inkjet.mpc.share import Share


class Iterates(Protocol):
    exported: np.ndarray
    """The tile array (tile nodes, N) whose own rows a share exports and whose halo it
    imports each iteration: ∇g^s, or the direction d^s."""

    def sums(self, prices: np.ndarray, first: bool) -> np.ndarray:
        """Line 8 at ``prices`` (after line 6 there), and each own region's partial sums."""
        ...

    def move(self, prices: np.ndarray, step: Step) -> None:
        """Line 10 on the tile, once the halo of ``exported`` is in; the new prices staged."""
        ...

    def final(self, prices: np.ndarray, step: Step) -> np.ndarray:
        """Line 10 on the own nodes only: λ^{s+1} after the last step, for the final values."""
        ...


class GradientIterates:
    """The paper's (``bb``): ∇g^s and ∇g^{s−1}, λ += γ ∇g (eq. 18), γ by eq. (19)."""

    def __init__(self, share: Share) -> None:
        tile, big_n = share.tile.n, share.qp.horizon
        self.share = share
        self.exported = np.zeros((tile, big_n))  # ∇g^s: own, then imported
        self.previous = np.zeros((tile, big_n))  # ∇g^{s−1}: the two swap every iteration
        self.step = 0.0

    def sums(self, prices: np.ndarray, first: bool) -> np.ndarray:
        previous = None if first else self.previous
        return self.share.gradient(prices, self.exported, previous, self.step)

    def move(self, prices: np.ndarray, step: Step) -> None:
        self.share.ascend(prices, step.gamma, self.exported)
        self.step = step.gamma
        self.exported, self.previous = self.previous, self.exported

    def final(self, prices: np.ndarray, step: Step) -> np.ndarray:
        own = self.share.own
        return prices[own] + step.gamma * self.exported[own]


class ScaledIterates:
    """BB in a metric under the non-monotone test (``nonmonotone-bb``, ``scaled-bb``).

    The direction d = P⁻¹ ∇g of the prices just evaluated, and the base — the last accepted
    prices' gradient (own nodes), direction (tile) and the step taken from them: the trial
    prices are base + γ d_base. ``node``: P is each node's lane block, else I.
    """

    def __init__(self, share: Share, node: bool) -> None:
        tile, own, big_n = share.tile.n, share.size, share.qp.horizon
        self.share, self.node = share, node
        self.exported = np.zeros((tile, big_n))  # d^s: own, then imported
        self.base_direction = np.zeros((tile, big_n))
        self.gradient = np.zeros((own, big_n))  # ∇g^s in the sums' row order
        self.base_gradient = np.zeros((own, big_n))
        self.base_step = 0.0

    def sums(self, prices: np.ndarray, first: bool) -> np.ndarray:
        return self.share.scaled_gradient(
            prices, self.gradient, self.exported, self.base_gradient, self.base_direction,
            self.base_step, first, self.node,
        )  # fmt: skip

    def move(self, prices: np.ndarray, step: Step) -> None:
        if step.retry:  # refused: from the base again, a shorter step along its direction
            self.share.ascend(prices, step.gamma - self.base_step, self.base_direction)
        else:  # accepted: these prices are the base
            self.share.ascend(prices, step.gamma, self.exported)
            self.exported, self.base_direction = self.base_direction, self.exported
            self.gradient, self.base_gradient = self.base_gradient, self.gradient
        self.base_step = step.gamma

    def final(self, prices: np.ndarray, step: Step) -> np.ndarray:
        own = self.share.own
        if step.retry:  # the solve ends on a refused point: the next trial, from the base
            return prices[own] + (step.gamma - self.base_step) * self.base_direction[own]
        return prices[own] + step.gamma * self.exported[own]


class NesterovIterates:
    """Nesterov's (``nesterov``): the tile's prices are the extrapolated y^s where line 6
    runs; the iterate λ^s and the direction d = D⁻¹ ∇g(y^s) beside them."""

    def __init__(self, share: Share) -> None:
        tile, big_n = share.tile.n, share.qp.horizon
        self.share = share
        self.exported = np.zeros((tile, big_n))  # d^s: own, then imported
        self.iterate = np.zeros((tile, big_n))  # λ^s

    def sums(self, prices: np.ndarray, first: bool) -> np.ndarray:
        if first:  # λ^1 = y^1, the warm start
            np.copyto(self.iterate, prices)
        return self.share.nesterov_gradient(prices, self.iterate, self.exported)

    def move(self, prices: np.ndarray, step: Step) -> None:
        self.share.extrapolate(prices, self.iterate, step.gamma, step.momentum, self.exported)

    def final(self, prices: np.ndarray, step: Step) -> np.ndarray:
        own = self.share.own  # λ^{s+1} = y^s + γ d^s
        return prices[own] + step.gamma * self.exported[own]


def iterates_for(share: Share) -> Iterates:
    """The iterates of the share's ``dual_step``."""
    if share.dual_step == "bb":
        return GradientIterates(share)
    if share.dual_step == "nesterov":
        return NesterovIterates(share)
    return ScaledIterates(share, node=lane_metric(share.dual_step, share.qp.horizon))
