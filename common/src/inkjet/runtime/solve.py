"""The coordinator's share of Algorithm 1 across processes, for one job.

Per iteration the coordinator receives four numbers per region (their
:class:`PartialSums`, one message per share), adds them in region order as
:meth:`DistributedMPC.solve` does, and broadcasts γ^s with the stop decision —
O(regions) traffic whatever the grid size. It
never builds a model: it assigns regions to live workers (a worker's regions are its
share), sends each region its scan and warm-start prices, and keeps the prices from layer
to layer.

If a worker holding a region disappears mid-solve, its regions are reassigned and the
layer's solve restarts from the prices the layer started with. Regions keep state between
iterations (their previous gradient and prices), so restarting from the start prices is the
only restart that reproduces the uninterrupted result exactly.
"""

from __future__ import annotations

import logging
import queue
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import zenoh

from inkjet.assembly import ControlModel
from inkjet.mpc.dmpc import PriceStep, add_by_region, by_node, past_deadline
from inkjet.runtime.assign import balance, regions_of
from inkjet.runtime.inbox import Inbox, SolveId
from inkjet.runtime.membership import WorkerChange
from inkjet.runtime.protocol import (
    DEFAULT_LIMITS,
    AssignBody,
    Keys,
    Kind,
    Limits,
    Message,
    ProtocolError,
    ReadyBody,
    StartBody,
    StepBody,
    decode_job_sample,
)
from inkjet.runtime.session import publish

log = logging.getLogger("inkjet.coordinator")

COORDINATOR = "coordinator"


class Reassign(Exception):
    """The current assignment cannot finish this solve (a worker is gone or stalled)."""


class JobCancelled(Exception):
    """The job was cancelled (or the coordinator is stopping) while solving."""


class JobFailed(Exception):
    """A worker cannot build the job; the reason is the message."""


@dataclass(frozen=True)
class LayerSolution:
    """What :class:`inkjet.mpc.dmpc.DMPCResult` says, for the distributed solve."""

    u: np.ndarray
    prices: np.ndarray
    iterations: int
    converged: bool
    seconds: float  # the attempt that finished, from its start messages to the last final
    residuals: list[float]
    restarts: int


class Ids:
    """Epochs and attempts that grow across coordinator restarts (µs clock, never repeating).

    Workers drop assignments and starts older than what they hold, so a restarted
    coordinator must not count from zero again.
    """

    def __init__(self) -> None:
        self._last = 0

    def next(self) -> int:
        self._last = max(self._last + 1, time.time_ns() // 1000)
        return self._last


Event = Message | WorkerChange


class DistributedSolver:
    """Solves the layers of one job on the live workers."""

    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        job: str,
        config: dict,
        model: ControlModel,
        live: Callable[[], list[str]],
        events: queue.Queue[Event],
        cancelled: Callable[[], bool],
        prices: np.ndarray | None = None,
        stall_seconds: float = 120.0,
        limits: Limits = DEFAULT_LIMITS,
    ) -> None:
        self.session, self.keys, self.job, self.config = session, keys, job, config
        self.model, self.live, self.events, self.cancelled = model, live, events, cancelled
        self.stall_seconds, self.limits = stall_seconds, limits
        big_n, n = model.qp.horizon, model.grid.n
        if prices is None:
            self.prices = np.zeros((n, big_n))
        else:  # λ by node and horizon step; older jobs stored it stacked by step
            self.prices = by_node(prices, big_n) if prices.ndim == 1 else prices.copy()
        self.assignment: dict[int, str] = {}
        self.shares: list[list[int]] = []  # each worker's regions, ordered by first region
        self.factors: dict[int, tuple[float, float, float]] = {}  # by a share's first region
        self.ids = Ids()
        self.epoch = 0
        self.inbox = Inbox(job, self._check, lookahead=1)
        self._subscribers = [
            session.declare_subscriber(key, self._on_sample)
            for key in (
                keys.ready(job),
                keys.layer_key(Kind.SUMS, job),
                keys.layer_key(Kind.FINAL, job),
            )
        ]

    def close(self) -> None:
        for subscriber in self._subscribers:
            subscriber.undeclare()
        for worker in sorted(set(self.assignment.values()) & set(self.live())):
            self._assign(worker, [], self.ids.next())

    def _on_sample(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        try:
            self.events.put(
                decode_job_sample(self.keys, key, sample.payload.to_bytes(), self.limits)
            )
        except ProtocolError as err:
            log.warning("dropped a message on %s: %s", key, err)

    # -- one layer --------------------------------------------------------------------------

    def solve(self, scan: np.ndarray, layer: int) -> LayerSolution:
        """Algorithm 1 for one layer; restarts (from the same prices) until a solve finishes."""
        restarts, begun = 0, None
        while True:
            try:
                self._ensure_assignment()
                start = time.perf_counter()  # like DMPCResult.seconds: the solve, not the setup
                begun = begun or start  # the layer deadline runs from the first attempt
                iterations, converged, residuals = self._attempt(scan, layer, begun)
                break
            except Reassign as why:
                restarts += 1
                log.warning(
                    "job %s layer %d: %s; reassigning its regions and restarting the "
                    "solve from the layer's start prices (restart %d)",
                    self.job,
                    layer,
                    why,
                    restarts,
                )
                self.factors = {}
        u, prices = self._collect_final(iterations)
        self.prices = prices
        return LayerSolution(
            u=u,
            prices=prices,  # the warm start, read-only from here on
            iterations=iterations,
            converged=converged,
            seconds=time.perf_counter() - start,
            residuals=residuals,
            restarts=restarts,
        )

    def _attempt(self, scan: np.ndarray, layer: int, begun: float) -> tuple[int, bool, list[float]]:
        """One solve attempt; ``begun`` is when the layer's first attempt began (deadline)."""
        c = self.model.job.controller
        solve = SolveId(layer, self.ids.next())
        self.inbox.begin(solve)
        for region in self.model.regions:
            publish(
                self.session,
                self.keys.layer_key(Kind.START, self.job, layer, region.index),
                Message(
                    Kind.START,
                    job=self.job,
                    layer=layer,
                    attempt=solve.attempt,
                    region=region.index,
                    sender=COORDINATOR,
                    body=StartBody(epoch=self.epoch),
                    arrays={"scan": scan[region.nodes], "prices": self.prices[region.nodes]},
                ),
            )
        leads = self.leads
        price_step = PriceStep(
            PriceStep.safe_step_from([self.factors[j] for j in leads]), c.tolerance
        )
        residuals: list[float] = []
        for s in range(1, c.max_iterations + 1):
            self._wait(lambda s=s: self._all_here(Kind.SUMS, s), f"the sums of iteration {s}")
            by_region = np.empty((len(self.model.regions), 4))
            for share in self.shares:
                by_region[share] = self._here(Kind.SUMS, share[0], s).arrays["sums"]
            sums = add_by_region(by_region)
            gamma = price_step.next_step(sums, first=s == 1)
            residuals.append(float(np.sqrt(sums.grad_sq)))
            converged = s > 1 and bool(price_step.converged(gamma, sums))
            stop = converged or s == c.max_iterations or past_deadline(begun, c.max_seconds)
            publish(
                self.session,
                self.keys.layer_key(Kind.STEP, self.job, layer),
                Message(
                    Kind.STEP,
                    job=self.job,
                    layer=layer,
                    attempt=solve.attempt,
                    iteration=s,
                    sender=COORDINATOR,
                    body=StepBody(gamma=gamma, stop=stop),
                ),
            )
            self.inbox.advance(s)
            if stop:
                self._wait(lambda s=s: self._all_here(Kind.FINAL, s), "the final values")
                return s, converged, residuals
        raise AssertionError("unreachable: the last iteration always stops")

    @property
    def leads(self) -> list[int]:
        """The first region of each share, which names it in ready, sums and final messages."""
        return [share[0] for share in self.shares]

    def _share_nodes(self, lead: int) -> np.ndarray:
        share = next(s for s in self.shares if s[0] == lead)
        return np.sort(np.concatenate([self.model.regions[j].nodes for j in share]))

    def _collect_final(self, s: int) -> tuple[np.ndarray, np.ndarray]:
        """u = clip(u_0 · v_nominal), exactly as DMPCResult.u; λ for the next warm start."""
        qp = self.model.qp
        # Every share answers for its nodes, and the shares cover the grid: no copy needed.
        u0, prices = np.empty(self.model.grid.n), np.empty_like(self.prices)
        for lead in self.leads:
            final = self._here(Kind.FINAL, lead, s)
            nodes = self._share_nodes(lead)
            u0[nodes] = final.arrays["u0"]
            prices[nodes] = final.arrays["prices"]
        return np.clip(u0 * qp.v_nominal, qp.v_min, qp.v_max), prices

    def _here(self, kind: Kind, region: int, s: int) -> Message:
        message = self.inbox.get(kind, region, s)
        assert message is not None
        return message

    def _all_here(self, kind: Kind, s: int) -> bool:
        return all(self.inbox.get(kind, j, s) is not None for j in self.leads)

    # -- assignment -------------------------------------------------------------------------

    def _ensure_assignment(self) -> None:
        """Balance the regions over the live workers and wait until every share is built."""
        while not self.live():
            log.info("job %s: waiting for a region worker to join", self.job)
            self._wait(lambda: bool(self.live()), "a worker to join", stall=False)
        live = self.live()
        wanted = balance([r.index for r in self.model.regions], live, self.assignment)
        if wanted == self.assignment and len(self.factors) == len(self.shares):
            return
        self.epoch = self.ids.next()
        self.assignment, self.factors = wanted, {}
        self.shares = sorted(regions_of(wanted, w) for w in set(wanted.values()))
        for worker in live:  # workers left without regions are told to release the job
            self._assign(worker, regions_of(wanted, worker), self.epoch)
        log.info(
            "job %s epoch %d: regions %s",
            self.job,
            self.epoch,
            {w: regions_of(wanted, w) for w in sorted(set(wanted.values()))},
        )
        begun = time.perf_counter()
        self._wait(lambda: len(self.factors) == len(self.shares), "the workers to build shares")
        log.info(
            "job %s epoch %d: %d shares ready in %.1f s",
            self.job,
            self.epoch,
            len(self.shares),
            time.perf_counter() - begun,
        )

    def _assign(self, worker: str, regions: list[int], epoch: int) -> None:
        publish(
            self.session,
            self.keys.assign(worker),
            Message(
                Kind.ASSIGN,
                job=self.job,
                sender=COORDINATOR,
                body=AssignBody(
                    epoch=epoch, regions=regions, shares=self.shares, config=self.config
                ),
            ),
        )

    # -- events -----------------------------------------------------------------------------

    def _wait(self, done: Callable[[], bool], what: str, stall: bool = True) -> None:
        """Handle events until ``done()``; a lost owner or a long silence means Reassign."""
        quiet_since = time.monotonic()
        while not done():
            if self.cancelled():
                raise JobCancelled(f"job {self.job} cancelled while waiting for {what}")
            try:
                event = self.events.get(timeout=0.25)
            except queue.Empty:
                if stall and time.monotonic() - quiet_since > self.stall_seconds:
                    raise Reassign(
                        f"nothing useful arrived for {self.stall_seconds:.0f} s "
                        f"while waiting for {what}"
                    ) from None
                continue
            if self._handle(event):
                quiet_since = time.monotonic()

    def _handle(self, event: Event) -> bool:
        """Apply one event; True if it moved the solve on."""
        if isinstance(event, WorkerChange):
            if not event.alive and event.worker in self.assignment.values():
                raise Reassign(
                    f"worker {event.worker} holding regions "
                    f"{regions_of(self.assignment, event.worker)} is gone"
                )
            return event.alive
        if event.job != self.job:
            log.warning("dropped %s: foreign, solving job %s", event.describe(), self.job)
            return False
        if event.kind is Kind.READY:
            return self._on_ready(event)
        return self.inbox.offer(event)

    def _on_ready(self, message: Message) -> bool:
        body = message.body
        assert isinstance(body, ReadyBody)
        if (
            body.epoch != self.epoch
            or message.region not in self.leads
            or self.assignment.get(message.region) != message.sender
        ):
            log.warning(
                "dropped %s: not from the owner of epoch %d", message.describe(), self.epoch
            )
            return False
        if body.error:
            raise JobFailed(f"worker {message.sender} cannot build its share: {body.error}")
        self.factors[message.region] = body.factors
        return True

    def _check(self, message: Message) -> str | None:
        """Sums and finals must come from the owner of the share they name, sized to it."""
        j = message.region
        if j not in self.leads:
            return f"region {j} does not name a share"
        if self.assignment.get(j) != message.sender:
            return f"sender {message.sender} does not hold region {j}"
        if message.kind is Kind.SUMS:
            share = next(s for s in self.shares if s[0] == j)
            shapes = {"sums": (len(share), 4)}
        elif message.kind is Kind.FINAL:
            m = self._share_nodes(j).size
            shapes = {"u0": (m,), "prices": (m, self.model.qp.horizon)}
        else:
            return f"the coordinator does not take {message.kind} here"
        for name, shape in shapes.items():
            array = message.arrays[name]
            if array.shape != shape or array.dtype != np.float64:
                return f"{name} of shape {array.shape} {array.dtype}, expected {shape} float64"
        return None
