"""The coordinator's share of Algorithm 1 across processes, for one job.

The algorithm is :class:`inkjet.mpc.algorithm.PriceRun`, the same as in one process, and its
messages are those of :mod:`inkjet.mpc.links`; this module publishes them, checks what
arrives and keeps the solve going when workers come and go. Per iteration the coordinator
receives four numbers per region (their partial sums, one message per share) and
broadcasts γ^s with the stop decision — O(regions) traffic whatever the grid size. It never
builds the grid's operators: it assigns tiles of regions to live workers (a worker's regions
are its share),
sends each region its scan and warm-start prices, and keeps the prices from layer to layer.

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
from dataclasses import replace
from functools import partial
from typing import Any

import numpy as np
import zenoh
from inkjet.mpc.algorithm import PriceRun, advance_all, warm_start_prices
from inkjet.mpc.exchange import lead, leads_of, share_nodes
from inkjet.mpc.job_model import ControlModel
from inkjet.mpc.links import MessagePriceLink, Outbox, shape_error
from inkjet.mpc.price_step import SUMS_COLUMNS, PriceStep
from inkjet.mpc.result import DMPCResult
from inkjet.mpc.settings import DMPCSettings
from inkjet.printing.controllers import LayerPlan
from inkjet.runtime.inbox import Inbox, SolveId
from inkjet.runtime.keys import Keys, decode_job_sample
from inkjet.runtime.messages import AssignBody, Kind, ReadyBody
from inkjet.runtime.session import publish, publish_message
from inkjet.runtime.wire import DEFAULT_LIMITS, Limits, Message, ProtocolError

from inkjet_coordinator.assign import balance, regions_of
from inkjet_coordinator.membership import WorkerChange

log = logging.getLogger("inkjet.coordinator")

COORDINATOR = "coordinator"


class Reassign(Exception):
    """The current assignment cannot finish this solve (a worker is gone or stalled)."""


class JobCancelled(Exception):
    """The job was cancelled (or the coordinator is stopping) while solving."""


class JobFailed(Exception):
    """A worker cannot build the job; the reason is the message."""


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
        config: dict[str, Any],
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
        self.settings = DMPCSettings.of(model.job.controller)
        self._prices = warm_start_prices(prices, model.grid.n, model.qp.horizon)
        self.assignment: dict[int, str] = {}
        self.shares: list[list[int]] = []  # each worker's regions, ordered by first region
        self.factors: dict[int, tuple[float, float, float]] = {}  # by a share's first region
        self.ids = Ids()
        self.epoch = 0
        self.last: DMPCResult | None = None  # the newest layer's solve, for its progress
        self.inbox = Inbox(job, self._check, lookahead=1)
        self._subscribers = [
            session.declare_subscriber(key, self._on_sample)
            for key in (
                keys.ready(job),
                keys.layer_key(Kind.SUMS, job),
                keys.layer_key(Kind.FINAL, job),
            )
        ]

    @property
    def prices(self) -> np.ndarray:
        """λ by node (n, N) the next layer starts from: the last layer's (or the ``prices``
        it was built with, a resumed print's), stored with each layer. Read-only."""
        return self._prices

    def remodel(self, model: ControlModel) -> None:
        """Plan the next layers on ``model`` (refitted, ``model.adapt``): the workers are
        assigned again with its settings and rebuild their shares; the prices stay."""
        self.model, self.config = model, model.job.model_dump(mode="json")
        self.factors = {}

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

    def solve(self, scan: np.ndarray, layer: int) -> DMPCResult:
        """Algorithm 1 for one layer; restarts (from the same prices) until a solve finishes."""
        restarts, deadline = 0, self.settings.deadline()
        while True:
            try:
                self._ensure_assignment()
                result = self._attempt(scan, layer, deadline)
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
        self._prices = result.prices  # the next layer's warm start
        self.last = replace(result, restarts=restarts)
        return self.last

    def plan(self, measured: np.ndarray, layer: int) -> LayerPlan:
        """The controller interface of :mod:`inkjet.printing.controllers`, on the cluster."""
        return LayerPlan.of(self.solve(measured, layer))

    def _attempt(self, scan: np.ndarray, layer: int, deadline: float | None) -> DMPCResult:
        """One solve attempt; the layer's deadline runs from its first attempt."""
        solve = SolveId(layer, self.ids.next())
        self.inbox.begin(solve)
        run = PriceRun(
            self.model.qp,
            self.model.regions,
            self.shares,
            PriceStep.safe_step_from([self.factors[lead] for lead in leads_of(self.shares)]),
            scan,
            self.prices,
            self.settings,
            deadline,
        )
        send = partial(publish_message, self.session, self.keys)
        link = MessagePriceLink(Outbox(send, self.job, solve, COORDINATOR), self.inbox, self.epoch)

        def moved_on() -> bool:
            advance_all(run, link)
            return run.done

        self._wait(moved_on, "the shares' sums and final values")
        assert run.result is not None
        return run.result

    def _share(self, named: int) -> list[int]:
        return next(share for share in self.shares if lead(share) == named)

    # -- assignment -------------------------------------------------------------------------

    def _ensure_assignment(self) -> None:
        """Balance the regions over the live workers and wait until every share is built."""
        while not self.live():
            log.info("job %s: waiting for a region worker to join", self.job)
            self._wait(lambda: bool(self.live()), "a worker to join", stall=False)
        live = self.live()
        wanted = balance(self.model.tiles(len(live)), live, self.assignment)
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
            or message.region not in leads_of(self.shares)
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
        if j not in leads_of(self.shares):
            return f"region {j} does not name a share"
        if self.assignment.get(j) != message.sender:
            return f"sender {message.sender} does not hold region {j}"
        share = self._share(j)
        if message.kind is Kind.SUMS:
            return shape_error(message, (len(share), SUMS_COLUMNS[self.settings.dual_step]))
        if message.kind is Kind.FINAL:
            m = share_nodes(self.model.regions, share).size
            return shape_error(message, (m,), (m, self.model.qp.horizon))
        return f"the coordinator does not take {message.kind} here"
