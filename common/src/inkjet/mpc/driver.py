"""Algorithm 1 as two message-driven halves, and the in-process transport that runs them.

The algorithm is written once, here, and only the way its messages travel differs:

* :class:`ShareRun` — a share's side of one solve (lines 6, 8 and 10): from its regions'
  starts (scan and warm-start λ) to z and c, then per iteration the local minima, the
  gradient and partial sums, and the price update on the coordinator's step.
* :class:`PriceRun` — the coordinator's side (lines 9 and 11): the starts, the BB step
  from the shares' partial sums, the stop test, and the final pattern.

Each half is advanced by its owner as far as the messages that have arrived allow
(``advance`` returns False when it must wait), through a link: :class:`ShareLink` and
:class:`PriceLink`. :class:`MemoryBus` is the in-process link that :class:`DistributedMPC`
(``inkjet print``) uses; the region worker and the coordinator implement the same two
protocols with Zenoh messages, so the tests in one process run the distributed code path.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from enum import Enum
from typing import Literal, Protocol

import numpy as np

from inkjet.grid import Grid
from inkjet.mpc.dmpc import (
    LayerOperator,
    LocalSolver,
    PriceStep,
    Share,
    add_by_region,
    ascend,
    stacked,
)
from inkjet.mpc.exchange import ExchangePlan, ShareExchange
from inkjet.mpc.problem import LayerData, LayerQP
from inkjet.regions import Region
from inkjet.sweep import Band, lane_storage

Halo = Literal["price", "primal"]
"""What a region sends the shares whose bands reach it: λ^s, then [e^s | u^s]."""


@dataclass(frozen=True)
class DMPCResult:
    """One layer's solve, in one process or on a cluster."""

    u: np.ndarray  # droplet pattern to apply, pL by node, within [v_min, v_max]
    prices: np.ndarray  # λ by node and horizon step (n, N): the next layer's warm start
    iterations: int
    converged: bool
    seconds: float  # from the starts to the last share's final values
    residuals: list[float]  # ‖∇g^s‖ per iteration
    restarts: int = 0  # solves begun again after a worker was lost (cluster only)
    x: np.ndarray | None = None  # stacked [e_1 … e_N, u_0 … u_{N−1}] (in one process)


class ShareLink(Protocol):
    """What a share receives and sends during one solve."""

    def start(self, region: int) -> tuple[np.ndarray, np.ndarray] | None:
        """The region's scan (nodes,) and warm-start λ (nodes, N), once they are here."""
        ...

    def values(self, kind: Halo, region: int, iteration: int) -> np.ndarray | None:
        """The region's exported values of ``kind`` at ``iteration``, once they are here."""
        ...

    def step(self, iteration: int) -> tuple[float, bool] | None:
        """(γ^s, stop) for ``iteration``, once the coordinator has sent it."""
        ...

    def send_values(self, kind: Halo, region: int, iteration: int, values: np.ndarray) -> None: ...

    def send_sums(self, lead: int, iteration: int, sums: np.ndarray) -> None: ...

    def send_final(self, lead: int, iteration: int, u0: np.ndarray, prices: np.ndarray) -> None: ...


class PriceLink(Protocol):
    """What the coordinator's side sends and receives during one solve."""

    def send_start(self, region: int, scan: np.ndarray, prices: np.ndarray) -> None: ...

    def sums(self, lead: int, iteration: int) -> np.ndarray | None:
        """The share's per-region partial sums (regions, 4) at ``iteration``."""
        ...

    def send_step(self, iteration: int, gamma: float, stop: bool) -> None: ...

    def final(self, lead: int, iteration: int) -> tuple[np.ndarray, np.ndarray] | None:
        """The share's u_0 (nodes,) and λ (nodes, N) after the last iteration."""
        ...


class Phase(Enum):
    STARTS = "waiting for the starts of the band's regions"
    PRICES = "waiting for halo prices"
    PRIMAL = "waiting for halo primal values"
    STEP = "waiting for the step size"
    DONE = "done"


class ShareRun:
    """One share's side of one solve; arrays are (nodes, N), one lane per horizon step.

    ``references`` are r_0 … r_N on the share's band (mm), ``u_ref`` ū on its own nodes (pL).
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
        self.lead = share.regions[0].index  # names the share in its sums and final values
        self.phase = Phase.STARTS
        self.iteration = 1
        big_n, band = share.qp.horizon, share.band.n
        # (own nodes, N) each once the solve begins: λ, [e | u] and ∇g of the share
        self.prices = self.primal = self.gradient = np.empty((0, big_n))
        # the adjoint sweeps in the band's prices: lane storage, so without a copy
        self._band = {"price": lane_storage(band, big_n), "primal": np.zeros((band, 2 * big_n))}

    def advance(self, link: ShareLink) -> bool:
        """Take the next step if its messages are here; False if it must wait."""
        share, s = self.share, self.iteration
        if self.phase is Phase.STARTS:
            return self._begin(link)
        if self.phase is Phase.PRICES:
            prices = self._gathered(link, "price", self.prices)
            if prices is None:
                return False
            share.local_minimum(prices, scratch=True)  # line 6
            self.primal = share.primal
            self._send_exports(link, "primal", self.primal)
            self.phase = Phase.PRIMAL
            return True
        if self.phase is Phase.PRIMAL:
            primal = self._gathered(link, "primal", self.primal)
            if primal is None:
                return False
            big_n = share.qp.horizon
            self.gradient = share.gradient(primal[:, :big_n], primal[:, big_n:])  # line 8
            link.send_sums(self.lead, s, share.partial_sums(self.gradient, self.prices))
            self.phase = Phase.STEP
            return True
        if self.phase is Phase.STEP:
            step = link.step(s)
            if step is None:
                return False
            gamma, stop = step
            ascend(self.prices, gamma, self.gradient)  # line 10; the sums keep the old
            if stop:
                u0 = self.primal[:, share.qp.horizon].copy()
                link.send_final(self.lead, s, u0, self.prices)
                self.phase = Phase.DONE
            else:
                self.iteration, self.phase = s + 1, Phase.PRICES
                self._send_exports(link, "price", self.prices)
            return True
        return False

    @property
    def done(self) -> bool:
        return self.phase is Phase.DONE

    def _begin(self, link: ShareLink) -> bool:
        """With every start here: this layer's z and c, then the first price exports."""
        starts = {j: link.start(j) for j in self.exchange.starts}
        if any(start is None for start in starts.values()):
            return False
        share = self.share
        scan, prices = np.zeros(share.band.n), self._band["price"]
        for j, place in self.exchange.starts.items():
            region_scan, region_prices = starts[j]  # type: ignore[misc]
            scan[place.positions] = region_scan[place.picks]
            prices[place.positions] = region_prices[place.picks]
        share.start_layer(*share.layer_data(scan, self.references, self.u_ref))
        self.prices = prices[share.own].copy()
        self._send_exports(link, "price", self.prices)
        self.phase = Phase.PRICES
        return True

    def _gathered(self, link: ShareLink, kind: Halo, own: np.ndarray) -> np.ndarray | None:
        """The band's values: ``own`` on the share's nodes, the neighbours' exports around."""
        received = [link.values(kind, p, self.iteration) for p in self.exchange.sources]
        if any(values is None for values in received):
            return None
        band = self._band[kind]
        band[self.share.own] = own  # with the sources below, every node of the band is set
        for p, values in zip(self.exchange.sources, received, strict=True):
            place = self.exchange.imports[p]
            band[place.positions] = values[place.picks]  # type: ignore[index]
        return band

    def _send_exports(self, link: ShareLink, kind: Halo, own: np.ndarray) -> None:
        for region, rows in self.exchange.exports.items():
            link.send_values(kind, region, self.iteration, own[rows])


class PriceRun:
    """The coordinator's side of one solve: starts, BB steps, the stop test, the result.

    ``shares`` are the regions of each share (sorted, ordered by first region);
    ``prices`` λ by node (n, N) from the previous layer; ``deadline`` a perf_counter time
    after which the solve stops with the last local minima.
    """

    def __init__(
        self,
        qp: LayerQP,
        regions: list[Region],
        shares: list[list[int]],
        safe_step: float,
        tolerance: float,
        max_iterations: int,
        scan: np.ndarray,
        prices: np.ndarray,
        deadline: float | None = None,
    ) -> None:
        self.qp, self.regions, self.shares = qp, regions, shares
        self.scan, self.prices = scan, prices
        self.max_iterations, self.deadline = max_iterations, deadline
        self.price_step = PriceStep(safe_step, tolerance)
        self.share_nodes = [np.sort(np.concatenate([regions[j].nodes for j in s])) for s in shares]
        self.iteration = 1
        self.residuals: list[float] = []
        self.converged = False
        self.result: DMPCResult | None = None
        self._began = time.perf_counter()
        self._started = False
        self._stopped = False

    @property
    def leads(self) -> list[int]:
        return [share[0] for share in self.shares]

    def advance(self, link: PriceLink) -> bool:
        """Take the next step if its messages are here; False if it must wait."""
        if not self._started:
            for region in self.regions:
                link.send_start(region.index, self.scan[region.nodes], self.prices[region.nodes])
            self._started = True
            return True
        if not self._stopped:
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
        by_region = np.empty((len(self.regions), 4))
        for share, sums in zip(self.shares, received, strict=True):
            by_region[share] = sums
        sums = add_by_region(by_region)
        gamma = self.price_step.next_step(sums, first=s == 1)  # eq. 19
        self.residuals.append(float(np.sqrt(sums.grad_sq)))
        self.converged = s > 1 and bool(self.price_step.converged(gamma, sums))  # line 11
        late = self.deadline is not None and time.perf_counter() > self.deadline
        self._stopped = self.converged or s == self.max_iterations or late
        link.send_step(s, gamma, self._stopped)
        if not self._stopped:
            self.iteration = s + 1
        return True

    def _finish(self, link: PriceLink) -> bool:
        """u = clip(u_0 · v_nominal) and λ, gathered from the shares, which cover the grid."""
        finals = [link.final(lead, self.iteration) for lead in self.leads]
        if any(final is None for final in finals):
            return False
        qp, n = self.qp, self.scan.size
        u0, prices = np.empty(n), np.empty((n, qp.horizon))
        for nodes, (share_u0, share_prices) in zip(self.share_nodes, finals, strict=True):  # type: ignore[misc]
            u0[nodes], prices[nodes] = share_u0, share_prices
        self.result = DMPCResult(
            u=np.clip(u0 * qp.v_nominal, qp.v_min, qp.v_max),
            prices=prices,
            iterations=self.iteration,
            converged=self.converged,
            seconds=time.perf_counter() - self._began,
            residuals=self.residuals,
        )
        return True


class MemoryBus:
    """The in-process link: messages are array references in dictionaries, never copied."""

    def __init__(self) -> None:
        self._starts: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._values: dict[tuple[Halo, int, int], np.ndarray] = {}
        self._sums: dict[tuple[int, int], np.ndarray] = {}
        self._steps: dict[int, tuple[float, bool]] = {}
        self._finals: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}

    # the coordinator's side
    def send_start(self, region: int, scan: np.ndarray, prices: np.ndarray) -> None:
        self._starts[region] = (scan, prices)

    def sums(self, lead: int, iteration: int) -> np.ndarray | None:
        return self._sums.get((lead, iteration))

    def send_step(self, iteration: int, gamma: float, stop: bool) -> None:
        self._steps[iteration] = (gamma, stop)
        # every share has read the values of this iteration before it sent its sums
        self._values = {k: v for k, v in self._values.items() if k[2] > iteration}

    def final(self, lead: int, iteration: int) -> tuple[np.ndarray, np.ndarray] | None:
        return self._finals.get((lead, iteration))

    # the shares' side
    def start(self, region: int) -> tuple[np.ndarray, np.ndarray] | None:
        return self._starts.get(region)

    def values(self, kind: Halo, region: int, iteration: int) -> np.ndarray | None:
        return self._values.get((kind, region, iteration))

    def step(self, iteration: int) -> tuple[float, bool] | None:
        return self._steps.get(iteration)

    def send_values(self, kind: Halo, region: int, iteration: int, values: np.ndarray) -> None:
        self._values[(kind, region, iteration)] = values

    def send_sums(self, lead: int, iteration: int, sums: np.ndarray) -> None:
        self._sums[(lead, iteration)] = sums

    def send_final(self, lead: int, iteration: int, u0: np.ndarray, prices: np.ndarray) -> None:
        self._finals[(lead, iteration)] = (u0, prices)


class DistributedMPC:
    """Algorithm 1 in one process: the shares and the coordinator's side over a MemoryBus.

    ``shares`` lists the regions of each share (default: one share of all regions, whose
    operator covers the whole grid and is exact); each share's operator is made for its
    rows widened by ``halo`` rows, and it reads its neighbours' exports, exactly as on a
    cluster. Prices are warm-started from layer to layer.
    """

    def __init__(
        self,
        qp: LayerQP,
        grid: Grid,
        regions: list[Region],
        operator_for: Callable[[Band], LayerOperator],
        halo: int,
        tolerance: float = 1e-4,
        max_iterations: int = 500,
        solver: LocalSolver = "closed_form",
        shares: list[list[int]] | None = None,
        max_seconds: float | None = None,
    ) -> None:
        self.qp, self.regions = qp, regions
        plan = ExchangePlan.build(grid, regions, shares or [[r.index for r in regions]], halo)
        self.plan = plan
        self.shares = [
            Share(qp, [regions[j] for j in held], operator_for(band), solver)
            for held, band in zip(plan.shares, plan.bands, strict=True)
        ]
        self.exchanges = [plan.view(k, share.nodes) for k, share in enumerate(self.shares)]
        self.safe_step = PriceStep.safe_step_from([s.lipschitz_factors() for s in self.shares])
        self.tolerance, self.max_iterations, self.max_seconds = (
            tolerance,
            max_iterations,
            max_seconds,
        )
        self.prices = np.zeros((grid.n, qp.horizon))

    def layer_data(
        self, heights: np.ndarray, references: np.ndarray, u_ref: np.ndarray
    ) -> LayerData:
        """z and c as the shares compute them, for costs and comparisons with CMPC."""
        big_n, n = self.qp.horizon, self.prices.shape[0]
        z, c_u = np.empty((n, big_n)), np.empty((n, big_n))
        for share in self.shares:
            z[share.where], c_u[share.where] = share.layer_data(
                heights[share.band.span], references[:, share.band.span], u_ref[:, share.where]
            )
        c = np.concatenate([np.zeros(big_n * n), stacked(c_u)])
        u_bar = np.asarray(u_ref, dtype=float) / self.qp.v_nominal
        return LayerData(
            z=stacked(z), c=c, constant=self.qp.weights.r * float(np.vdot(u_bar, u_bar))
        )

    def solve(self, heights: np.ndarray, references: np.ndarray, u_ref: np.ndarray) -> DMPCResult:
        """One layer from the scan ``heights`` (mm), r_0 … r_N (mm) and ū (pL)."""
        deadline = None if self.max_seconds is None else time.perf_counter() + self.max_seconds
        price_run = PriceRun(
            self.qp, self.regions, self.plan.shares, self.safe_step, self.tolerance,
            self.max_iterations, np.asarray(heights, dtype=float), self.prices, deadline,
        )  # fmt: skip
        runs = [
            ShareRun(share, exchange, references[:, share.band.span], u_ref[:, share.where])
            for share, exchange in zip(self.shares, self.exchanges, strict=True)
        ]
        bus = MemoryBus()
        while not price_run.done:
            moved = price_run.advance(bus)
            for run in runs:
                while run.advance(bus):
                    moved = True
            if not moved:
                raise RuntimeError("Algorithm 1 stalled in one process: a share misses a message")
        result = price_run.result
        assert result is not None
        self.prices = result.prices
        big_n, n = self.qp.horizon, self.prices.shape[0]
        errors, inputs = np.empty((n, big_n)), np.empty((n, big_n))
        for run in runs:
            errors[run.share.where] = run.primal[:, :big_n]
            inputs[run.share.where] = run.primal[:, big_n:]
        return replace(result, x=np.concatenate([stacked(errors), stacked(inputs)]))
