"""Algorithm 1 (paper §IV-C) as two message-driven halves, written once for every transport.

Where each line of Algorithm 1 is computed:

====  =====================================================  ==========================
line  what                                                   where
====  =====================================================  ==========================
3     λ^0 = the previous layer's prices                     :class:`PriceRun` (starts)
6     x_j^{s+1} = argmin L_j(x_j, λ^s), box-bounded         :meth:`Share.local_minimum`
8     ∇g^s = F x^s − z, the share's block (and the sums)    :meth:`Iterates.sums`
9     γ^s from the partial sums (eq. 19, or another rule)   :meth:`StepRule.decide`
10    λ^{s+1} = λ^s + γ^s ∇g^s on the share's tile          :meth:`Iterates.move`
11    ‖λ^{s+1} − λ^s‖ / ‖λ^s‖ ≤ Λ                            :func:`line_11`
13    u_L = clip(u_0 · v_nominal) from the last iterate     :class:`PriceRun` (finish)
====  =====================================================  ==========================

* :class:`ShareRun` — a share's side of one solve: from its regions' starts (scan and
  warm-start λ) to z and c, then per iteration lines 6, 8 and 10.
* :class:`PriceRun` — the coordinator's side: the starts, lines 9 and 11, the final pattern.

``controller.dual_step`` picks the step of lines 9–10: the paper's BB along ∇g, or a rule
of :mod:`inkjet.mpc.price_step` that moves along a direction scaled by a metric, with
momentum, or refuses a trial point; the share's arrays for each are
:mod:`inkjet.mpc.iterates`, and every one of them is these same two halves and messages.

Each half is advanced by its owner as far as the messages that have arrived allow
(``advance`` returns False when it must wait; :func:`advance_all` loops to there), through
a link: :class:`ShareLink` and :class:`PriceLink`. Their calls become the same messages
everywhere (:mod:`inkjet.mpc.links`): on Zenoh between the region workers and the
coordinator, in memory in :class:`inkjet.mpc.dmpc.DistributedMPC` (``inkjet print``), so
the tests in one process run the distributed code path.
"""

from __future__ import annotations

import time
from enum import Enum
from typing import Protocol, TypeVar

import numpy as np

from inkjet.model.regions import Region
from inkjet.mpc.exchange import ShareExchange, lead, leads_of, share_nodes, take_rows
from inkjet.mpc.iterates import iterates_for
from inkjet.mpc.price_step import Step, add_by_region, line_11, step_rule
from inkjet.mpc.problem import LayerQP, by_node
from inkjet.mpc.result import DMPCResult, StopReason
from inkjet.mpc.settings import DMPCSettings
from inkjet.mpc.share import Share


class ShareLink(Protocol):
    """What a share receives and sends during one solve."""

    def start(self, region: int) -> tuple[np.ndarray, np.ndarray] | None:
        """The region's scan (nodes,) and warm-start λ (nodes, N), once they are here."""
        ...

    def gradient(self, region: int, iteration: int) -> np.ndarray | None:
        """The region's exported ∇g^s (exported nodes, N), once it is here."""
        ...

    def step(self, iteration: int) -> tuple[Step, bool] | None:
        """(the step, stop) for ``iteration``, once the coordinator has sent it."""
        ...

    def send_gradient(self, region: int, iteration: int, values: np.ndarray) -> None: ...

    def send_sums(self, lead: int, iteration: int, sums: np.ndarray) -> None: ...

    def send_final(self, lead: int, iteration: int, u0: np.ndarray, prices: np.ndarray) -> None: ...


class PriceLink(Protocol):
    """What the coordinator's side sends and receives during one solve."""

    def send_start(self, region: int, scan: np.ndarray, prices: np.ndarray) -> None: ...

    def sums(self, lead: int, iteration: int) -> np.ndarray | None:
        """The share's per-region partial sums (regions, the rule's columns) at ``iteration``."""
        ...

    def send_step(self, iteration: int, step: Step, stop: bool) -> None: ...

    def final(self, lead: int, iteration: int) -> tuple[np.ndarray, np.ndarray] | None:
        """The share's u_0 (nodes,) and λ (nodes, N) after the last iteration."""
        ...


LinkT = TypeVar("LinkT", contravariant=True)


class Advancing(Protocol[LinkT]):
    """Either half of a solve (or a team of shares): it moves on through a link."""

    def advance(self, link: LinkT) -> bool:
        """Take the next step if its messages are here; False if it must wait."""
        ...


def advance_all(run: Advancing[LinkT], link: LinkT) -> bool:
    """Advance ``run`` as far as the messages that are here allow; True if it moved."""
    moved = False
    while run.advance(link):
        moved = True
    return moved


class Phase(Enum):
    STARTS = "waiting for the starts of the tile's regions"
    STEP = "waiting for the step size"
    GRADIENTS = "waiting for the neighbours' gradients on the halo"
    DONE = "done"


class ShareRun:
    """One share's side of one solve; arrays are (nodes, N), one lane per horizon step.

    The share keeps λ on its whole tile: the starts bring it, and every iteration moves
    it by λ += γ ∇g (or γ times the direction of its dual step) with its own values on
    its nodes and its neighbours' on the halo — the same arithmetic on the same values as
    the neighbours', so the tile's λ is theirs to the last bit. An iteration thus waits for
    two messages in turn: the sums going out (with the exports beside them), and the step
    coming back.

    ``references`` are r_0 … r_N and ``u_ref`` ū on the share's tile (mm, pL).
    """

    def __init__(
        self,
        share: Share,
        exchange: ShareExchange,
        references: np.ndarray,
        u_ref: np.ndarray,
    ) -> None:
        self.share, self.exchange = share, exchange
        self.references, self.u_ref = references, u_ref
        self.lead = lead([r.index for r in share.regions])
        self.phase = Phase.STARTS
        self.iteration = 1
        big_n, tile = share.qp.horizon, share.tile.n
        self.prices = np.zeros((tile, big_n))  # λ^s on the tile, where line 6 runs
        self.iterates = iterates_for(share)
        # the tile rows of each own region's exported nodes
        self.exports = {j: share.own_rows[rows] for j, rows in exchange.exports.items()}
        self.step = Step(0.0)

    def advance(self, link: ShareLink) -> bool:
        """Take the next step if its messages are here; False if it must wait."""
        if self.phase is Phase.STARTS:
            return self._begin(link)
        if self.phase is Phase.STEP:
            return self._on_step(link)
        if self.phase is Phase.GRADIENTS:
            return self._on_gradients(link)
        return False

    @property
    def done(self) -> bool:
        return self.phase is Phase.DONE

    def _begin(self, link: ShareLink) -> bool:
        """With every start here: this layer's z and c and λ^1 on the tile, then s = 1."""
        starts = {j: link.start(j) for j in self.exchange.starts}
        if any(start is None for start in starts.values()):
            return False
        share = self.share
        scan = np.zeros(share.tile.n)
        for j, place in self.exchange.starts.items():
            region_scan, region_prices = starts[j]  # type: ignore[misc]
            scan[place.positions] = region_scan[place.picks]
            place.put(region_prices, self.prices)
        share.start_layer(*share.layer_data(scan, self.references, self.u_ref))
        self._iterate(link, staged=False)
        return True

    def _iterate(self, link: ShareLink, staged: bool) -> None:
        """Lines 6 and 8 on the tile, then the sums out and the gradient exports after them:
        the step waits for the sums, the exports are read only once the step is here.

        ``staged``: line 10 has left λ^s where line 6's adjoint sweep runs.
        """
        s = self.iteration
        self.share.local_minimum(self.prices, staged)  # line 6
        sums = self.iterates.sums(self.prices, first=s == 1)  # line 8, and line 9's sums
        link.send_sums(self.lead, s, sums)
        exported = self.iterates.exported
        for region, rows in self.exports.items():
            link.send_gradient(region, s, take_rows(exported, rows))
        self.phase = Phase.STEP

    def _on_step(self, link: ShareLink) -> bool:
        step = link.step(self.iteration)
        if step is None:
            return False
        self.step, stop = step
        if stop:  # line 10 on the own nodes is all the final values need
            prices = self.iterates.final(self.prices, self.step)
            u0 = self.share.inputs[self.share.own, 0]
            link.send_final(self.lead, self.iteration, u0, prices)
            self.phase = Phase.DONE
        else:
            self.phase = Phase.GRADIENTS
        return True

    def _on_gradients(self, link: ShareLink) -> bool:
        """With the halo's exports here: λ^{s+1} = λ^s + γ^s ∇g^s on the tile (line 10)."""
        s = self.iteration
        received = [link.gradient(p, s) for p in self.exchange.sources]
        if any(values is None for values in received):
            return False
        for p, values in zip(self.exchange.sources, received, strict=True):
            place = self.exchange.imports[p]
            place.put(values, self.iterates.exported)  # type: ignore[arg-type]
        self.iterates.move(self.prices, self.step)  # line 10
        self.iteration = s + 1
        self._iterate(link, staged=True)
        return True


def warm_start_prices(prices: np.ndarray | None, n: int, horizon: int) -> np.ndarray:
    """λ^0 of a layer's solve (line 3) by node, (n, N): the previous layer's λ.

    Zero before a print's first layer (``prices`` None); else ``prices`` by node (n, N), or
    stacked by horizon step (n·N,) as older jobs stored them. Always a new array: a solve
    never writes into the λ it starts from, and the caller's may change afterwards.
    """
    if prices is None:
        return np.zeros((n, horizon))
    start = by_node(prices, horizon) if prices.ndim == 1 else np.array(prices, dtype=float)
    if start.shape != (n, horizon):
        raise ValueError(
            f"warm-start prices of shape {prices.shape} do not fit {n} nodes × horizon {horizon}"
        )
    return start


class PriceRun:
    """The coordinator's side of one solve: starts, steps, the stop test, the result.

    ``shares`` are the regions of each share (sorted, ordered by first region);
    ``prices`` λ by node (n, N) from the previous layer; ``deadline`` a perf_counter time
    after which the solve stops with the last local minima (see
    :meth:`DMPCSettings.deadline`, which a layer's restarts share).
    """

    def __init__(
        self,
        qp: LayerQP,
        regions: list[Region],
        shares: list[list[int]],
        safe_step: float,
        scan: np.ndarray,
        prices: np.ndarray,
        settings: DMPCSettings,
        deadline: float | None = None,
    ) -> None:
        self.qp, self.regions, self.shares = qp, regions, shares
        self.scan, self.prices = scan, prices
        self.max_iterations, self.deadline = settings.max_iterations, deadline
        self.tolerance = settings.tolerance
        self.rule = step_rule(settings.dual_step, safe_step, settings.tolerance, qp.horizon)
        self.share_nodes = [share_nodes(regions, s) for s in shares]
        self.iteration = 1
        self.residuals: list[float] = []
        self.price_changes: list[float] = []
        self.stop: StopReason | None = None
        self.result: DMPCResult | None = None
        self._began = time.perf_counter()
        self._started = False

    @property
    def leads(self) -> list[int]:
        return leads_of(self.shares)

    def advance(self, link: PriceLink) -> bool:
        """Take the next step if its messages are here; False if it must wait."""
        if not self._started:
            for region in self.regions:
                link.send_start(region.index, self.scan[region.nodes], self.prices[region.nodes])
            self._started = True
            return True
        if self.stop is None:
            return self._step(link)
        if self.result is None:
            return self._finish(link)
        return False

    @property
    def done(self) -> bool:
        return self.result is not None

    def _step(self, link: PriceLink) -> bool:
        s = self.iteration
        received = [link.sums(lead, s) for lead in self.leads]
        if any(sums is None for sums in received):
            return False
        by_region = np.empty((len(self.regions), self.rule.columns))
        for share, sums in zip(self.shares, received, strict=True):
            by_region[share] = sums
        decision = self.rule.decide(add_by_region(by_region), first=s == 1)  # line 9
        self.residuals.append(decision.residual)
        self.price_changes.append(decision.change)
        converged = decision.accepted and line_11(decision.change, decision.norm, self.tolerance)
        self.stop = self._stop_reason(s > 1 and converged)
        link.send_step(s, decision.step, self.stop is not None)
        if self.stop is None:
            self.iteration = s + 1
        return True

    def _stop_reason(self, converged: bool) -> StopReason | None:
        """Line 11's test (``converged``), s_max or the deadline; None to go on."""
        if converged:
            return "converged"
        if self.iteration == self.max_iterations:
            return "iteration limit"
        if self.deadline is not None and time.perf_counter() > self.deadline:
            return "deadline"
        return None

    def _finish(self, link: PriceLink) -> bool:
        """u = clip(u_0 · v_nominal) and λ, gathered from the shares, which cover the grid."""
        stop = self.stop
        assert stop is not None, "a solve finishes once it has stopped"
        finals = [link.final(lead, self.iteration) for lead in self.leads]
        ready = [final for final in finals if final is not None]
        if len(ready) < len(finals):
            return False
        qp, n = self.qp, self.scan.size
        u0, prices = np.empty(n), np.empty((n, qp.horizon))
        for nodes, (share_u0, share_prices) in zip(self.share_nodes, ready, strict=True):
            u0[nodes], prices[nodes] = share_u0, share_prices
        self.result = DMPCResult(
            u=np.clip(u0 * qp.v_nominal, qp.v_min, qp.v_max),
            status=stop,
            converged=self.stop == "converged",
            iterations=self.iteration,
            seconds=time.perf_counter() - self._began,
            prices=prices,
            residuals=self.residuals,
            price_changes=self.price_changes,
        )
        return True
