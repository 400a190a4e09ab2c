"""The region worker: holds a share of a job (some of its regions) and runs its part of Alg. 1.

A worker builds only its share: the sweeps over the share's rows and the halo, never the
whole grid's model. The algorithm is :class:`inkjet.mpc.algorithm.ShareRun`, the same one
``inkjet print`` runs in one process; the worker only carries its messages: a
:class:`WorkerLink` reads the starts, halo values and steps that have arrived and
publishes what the run sends.

A worker is event driven: one thread takes decoded messages off a queue and advances the
share as far as the messages allow.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import partial
from typing import ClassVar

import numpy as np
import zenoh
from inkjet.assembly import ControlModel, build_control_model
from inkjet.config import ConfigError, JobConfig, parse_job
from inkjet.library import DropletLibraryError
from inkjet.mpc.algorithm import ExportKind, Phase, ShareRun
from inkjet.mpc.exchange import ExchangePlan, ShareExchange
from inkjet.mpc.settings import DMPCSettings
from inkjet.mpc.share import Share
from inkjet.runtime.inbox import Inbox, SolveId
from inkjet.runtime.protocol import (
    DEFAULT_LIMITS,
    NAME_PATTERN,
    AssignBody,
    Keys,
    Kind,
    Limits,
    Message,
    ProtocolError,
    ReadyBody,
    StartBody,
    StepBody,
    decode,
    decode_job_sample,
)
from inkjet.runtime.session import SessionSettings, close, open_session, publish
from pydantic import Field

log = logging.getLogger("inkjet.worker")


class WorkerSettings(SessionSettings):
    """Region worker settings (flags or INKJET_* variables)."""

    certificate_role: ClassVar[str] = "worker"

    worker_id: str = Field(
        default_factory=lambda: f"worker-{uuid.uuid4().hex[:8]}",
        pattern=NAME_PATTERN,
        description="Unique id of this worker (env INKJET_WORKER_ID; default: random)",
    )
    peer_fallback_seconds: float = Field(
        10.0,
        gt=0,
        description="In peer mode: after this long without halo values from the "
        "neighbours, go through the router instead (env INKJET_PEER_FALLBACK_SECONDS)",
    )


@dataclass
class HeldJob:
    """One job's cheap model, this worker's share of it and the exchange plan."""

    job: str
    raw: dict  # the config as assigned, to notice a different job under the same id
    config: JobConfig
    model: ControlModel
    epoch: int = -1
    plan: ExchangePlan | None = None
    index: int = -1  # of our share in plan.shares
    share: Share | None = None
    exchange: ShareExchange | None = None  # our part of the plan
    subscribers: list = field(default_factory=list)
    subscribed: list[str] = field(default_factory=list)  # their keys
    solve: SolveId | None = None
    starts: dict[int, Message] = field(default_factory=dict)  # of the current solve
    run: ShareRun | None = None  # the current solve, once its first start is here
    inbox: Inbox = field(init=False)

    @property
    def lead(self) -> int:
        """The region that names our share in ready, sums and final messages."""
        assert self.plan is not None
        return self.plan.lead(self.index)


class RegionWorker:
    """Event loop of one worker process."""

    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        worker_id: str,
        limits: Limits = DEFAULT_LIMITS,
        via_router: Callable[[], zenoh.Session] | None = None,
        fallback_seconds: float = 10.0,
    ) -> None:
        """``via_router`` opens a client session: given to a peer, which falls back to it
        when no halo value has come from its neighbours for ``fallback_seconds``."""
        self.session, self.keys, self.id, self.limits = session, keys, worker_id, limits
        self.via_router, self.fallback_seconds = via_router, fallback_seconds
        self.events: queue.Queue[tuple[str, bytes]] = queue.Queue()
        self.held: HeldJob | None = None
        self._declared: list = []  # the assignment subscriber and the liveliness token
        self._moved = time.monotonic()  # when the held share last advanced

    def _enqueue(self, sample: zenoh.Sample) -> None:
        self.events.put((str(sample.key_expr), sample.payload.to_bytes()))

    def run(self, stop: threading.Event) -> None:
        """Serve until ``stop`` is set; the liveliness token is the coordinator's view of us."""
        self._declare()
        log.info("worker %s ready for assignments", self.id)
        try:
            while not stop.is_set():
                try:
                    key, frame = self.events.get(timeout=0.2)
                except queue.Empty:
                    pass
                else:
                    self.handle(key, frame)
                if self._cut_off():
                    self._fall_back()
        finally:
            self._undeclare()
            self._release()

    def _declare(self) -> None:
        self._declared = [
            self.session.declare_subscriber(self.keys.assign(self.id), self._enqueue),
            self.session.liveliness().declare_token(self.keys.worker_alive(self.id)),
        ]

    def _undeclare(self) -> None:
        for declared in self._declared:
            declared.undeclare()
        self._declared = []

    def _cut_off(self) -> bool:
        """A peer waiting this long for halo values cannot reach its neighbours directly.

        Zenoh's router does not pass messages between two peers, so the only cure is to
        go through the router as a client.
        """
        run = self.held.run if self.held else None
        return (
            self.via_router is not None
            and run is not None
            and run.phase in (Phase.PRICES, Phase.PRIMAL)
            and time.monotonic() - self._moved > self.fallback_seconds
        )

    def _fall_back(self) -> None:
        """Reopen as a client of the router; the coordinator sees us leave and come back,
        and restarts the layer's solve, which now reaches everyone."""
        assert self.via_router is not None
        log.warning(
            "worker %s: no halo values from its neighbours for %.0f s in peer mode, so "
            "they cannot reach it directly; going through the router (client mode) from now on",
            self.id,
            self.fallback_seconds,
        )
        self._undeclare()
        held, self.held = self.held, None
        if held is not None:
            for subscriber in held.subscribers:
                subscriber.undeclare()
            held.subscribers, held.subscribed = [], []
        self.session.close()
        self.session, self.via_router = self.via_router(), None
        if held is not None:
            self._subscribe(held)
            held.solve, held.run, held.starts = None, None, {}
            self.held = held
        self._declare()

    def handle(self, key: str, frame: bytes) -> None:
        """Decode one received frame and act on it; anything invalid is logged and dropped."""
        try:
            if key == self.keys.assign(self.id):
                message = decode(frame, self.limits)
                if message.kind is not Kind.ASSIGN:
                    raise ProtocolError(f"{message.kind} on the assignment key")
                self._on_assign(message)
                return
            message = decode_job_sample(self.keys, key, frame, self.limits)
        except ProtocolError as err:
            log.warning("dropped a message on %s: %s", key, err)
            return
        held = self.held
        if held is None or message.job != held.job or held.share is None:
            log.warning(
                "dropped %s: foreign, this worker holds %s",
                message.describe(),
                held.job if held else "no job",
            )
            return
        if message.kind is Kind.START:
            self._on_start(held, message)
        elif message.kind in (Kind.PRICE, Kind.PRIMAL, Kind.STEP):
            held.inbox.offer(message)
        else:
            log.warning("dropped %s: workers do not take %s", message.describe(), message.kind)
            return
        self._advance(held)

    # -- assignment -------------------------------------------------------------------------

    def _on_assign(self, message: Message) -> None:
        body = message.body
        assert isinstance(body, AssignBody)
        held = self.held
        if held is not None and held.job == message.job and body.epoch <= held.epoch:
            log.warning(
                "dropped %s: epoch %d is not newer than %d",
                message.describe(),
                body.epoch,
                held.epoch,
            )
            return
        if held is not None and (held.job != message.job or held.raw != body.config):
            self._release()
            held = None
        if not body.regions:
            if held is not None:
                self._release()
            log.info("released job %s", message.job)
            return
        if held is None:
            held = self._load(message.job, body)
            if held is None:
                return
        held.epoch = body.epoch
        self._hold(held, body)

    def _refuse(self, job: str, body: AssignBody, reason: str) -> None:
        log.error("cannot hold regions %s of job %s: %s", body.regions, job, reason)
        self._send(
            Message(
                Kind.READY,
                job=job,
                region=min(body.regions),
                sender=self.id,
                body=ReadyBody(epoch=body.epoch, factors=(0.0, 0.0, 0.0), error=reason),
            )
        )

    def _load(self, job: str, body: AssignBody) -> HeldJob | None:
        """Read the job: grid, path, part, regions and model droplet (cheap at any size)."""
        try:
            config = parse_job(body.config)
            model = build_control_model(config)
        except (ConfigError, DropletLibraryError, ValueError) as err:
            self._refuse(job, body, str(err))
            return None
        held = HeldJob(job, body.config, config, model)
        held.inbox = Inbox(job, lambda m: _check_values(held, m))
        self.held = held
        return held

    def _hold(self, held: HeldJob, body: AssignBody) -> None:
        """Hold exactly ``body.regions`` from now on, and tell the coordinator they are ready."""
        model = held.model
        try:
            plan = ExchangePlan.build(model.grid, model.regions, body.shares, model.halo_rows)
            index = next(k for k, s in enumerate(plan.shares) if s == sorted(body.regions))
        except (ValueError, StopIteration):
            self._refuse(
                held.job, body, f"regions {body.regions} are not one of the shares {body.shares}"
            )
            return
        if (
            held.plan is None
            or held.plan.shares[held.index] != plan.shares[index]
            or (held.plan.bands[held.index] != plan.bands[index])
        ):
            regions = [model.regions[j] for j in plan.shares[index]]
            band = plan.bands[index]
            log.info(
                "job %s: building the share of regions %s, rows %d–%d (%d nodes)",
                held.job,
                plan.shares[index],
                band.row0,
                band.row0 + band.rows - 1,
                band.n,
            )
            settings = DMPCSettings.of(held.config.controller)
            held.share = Share(model.qp, regions, model.operator(band), settings.local_solver)
        held.plan, held.index = plan, index
        assert held.share is not None
        held.exchange = plan.view(index, held.share.nodes)
        held.solve, held.run, held.starts = None, None, {}
        self._subscribe(held)
        assert held.share is not None
        self._send(
            Message(
                Kind.READY,
                job=held.job,
                region=held.lead,
                sender=self.id,
                body=ReadyBody(epoch=held.epoch, factors=held.share.lipschitz_factors()),
            )
        )
        log.info("job %s epoch %d: holding regions %s", held.job, held.epoch, body.regions)

    def _subscribe(self, held: HeldJob) -> None:
        """Listen to the steps and to the starts and exports of every region the band reaches."""
        assert held.plan is not None
        mine = held.plan.shares[held.index]
        assert held.exchange is not None
        sources = held.exchange.sources
        keys = [self.keys.layer_key(Kind.STEP, held.job)]
        keys += [self.keys.layer_key(Kind.START, held.job, "*", j) for j in sorted(mine + sources)]
        for kind in (Kind.PRICE, Kind.PRIMAL):
            keys += [self.keys.layer_key(kind, held.job, "*", p) for p in sources]
        if keys == held.subscribed:
            return
        for subscriber in held.subscribers:
            subscriber.undeclare()
        held.subscribers = [self.session.declare_subscriber(k, self._enqueue) for k in keys]
        held.subscribed = keys

    def _release(self) -> None:
        if self.held is not None:
            for subscriber in self.held.subscribers:
                subscriber.undeclare()
            self.held = None

    # -- solving ----------------------------------------------------------------------------

    def _on_start(self, held: HeldJob, message: Message) -> None:
        body = message.body
        assert isinstance(body, StartBody) and held.exchange is not None
        assert held.share is not None
        j, solve = message.region, SolveId.of(message)
        if j not in held.exchange.starts or body.epoch != held.epoch:
            log.warning(
                "dropped %s: region %d epoch %d is not read here (epoch %d)",
                message.describe(),
                j,
                body.epoch,
                held.epoch,
            )
            return
        if held.solve is not None and solve < held.solve:
            log.warning("dropped %s: late, now in %s", message.describe(), held.solve)
            return
        if held.solve is None or solve > held.solve or held.run is None:
            share, model = held.share, held.model
            held.solve, held.starts = solve, {}
            held.run = ShareRun(
                share,
                held.exchange,
                model.references(solve.layer, share.band),
                model.input_references(solve.layer, share.nodes),
            )
            held.inbox.begin(solve)
        if j in held.starts:
            log.warning("dropped %s: duplicate start", message.describe())
            return
        nodes = held.model.regions[j].nodes.size
        scan, prices = message.arrays["scan"], message.arrays["prices"]
        if scan.shape != (nodes,) or prices.shape != (nodes, held.model.qp.horizon):
            log.warning("dropped %s: arrays of the wrong size", message.describe())
            return
        held.starts[j] = message

    def _advance(self, held: HeldJob) -> None:
        """Move the share on as far as the messages that are here allow."""
        run = held.run
        if run is None:
            return
        link, was_done = WorkerLink(self, held), run.done
        while run.advance(link):
            self._moved = time.monotonic()
        if run.phase is not Phase.STARTS:
            held.starts = {}
        if run.done and not was_done:
            log.info(
                "job %s %s: share done after %d iterations", held.job, held.solve, run.iteration
            )
        held.inbox.advance(run.iteration)

    def _send(self, message: Message) -> None:
        if message.kind is Kind.READY:
            key = self.keys.ready(message.job, message.region)
        else:
            key = self.keys.layer_key(message.kind, message.job, message.layer, message.region)
        publish(self.session, key, message)


class WorkerLink:
    """A :class:`ShareLink` over Zenoh: the held job's starts and inbox, and publishing."""

    def __init__(self, worker: RegionWorker, held: HeldJob) -> None:
        self.worker, self.held = worker, held

    def start(self, region: int) -> tuple[np.ndarray, np.ndarray] | None:
        message = self.held.starts.get(region)
        return None if message is None else (message.arrays["scan"], message.arrays["prices"])

    def values(self, kind: ExportKind, region: int, iteration: int) -> np.ndarray | None:
        message = self.held.inbox.get(Kind(kind), region, iteration)
        return None if message is None else message.arrays["values"]

    def step(self, iteration: int) -> tuple[float, bool] | None:
        message = self.held.inbox.get(Kind.STEP, -1, iteration)
        if message is None:
            return None
        body = message.body
        assert isinstance(body, StepBody)
        return body.gamma, body.stop

    def send_values(
        self, kind: ExportKind, region: int, iteration: int, values: np.ndarray
    ) -> None:
        self._send(Kind(kind), region, iteration, {"values": values})

    def send_sums(self, lead: int, iteration: int, sums: np.ndarray) -> None:
        self._send(Kind.SUMS, lead, iteration, {"sums": sums})

    def send_final(self, lead: int, iteration: int, u0: np.ndarray, prices: np.ndarray) -> None:
        self._send(Kind.FINAL, lead, iteration, {"u0": u0, "prices": prices})

    def _send(self, kind: Kind, region: int, iteration: int, arrays: dict[str, np.ndarray]) -> None:
        held = self.held
        assert held.solve is not None
        self.worker._send(
            Message(
                kind,
                job=held.job,
                layer=held.solve.layer,
                attempt=held.solve.attempt,
                iteration=iteration,
                region=region,
                sender=self.worker.id,
                arrays=arrays,
            )
        )


def _check_values(held: HeldJob, message: Message) -> str | None:
    """A price or primal message must have exactly the shape of its region's exports."""
    if message.kind is Kind.STEP:
        return None
    plan = held.plan
    if plan is None or not 0 <= message.region < len(plan.regions):
        return f"region {message.region} does not exist"
    lanes = held.model.qp.horizon * (1 if message.kind is Kind.PRICE else 2)
    expected = (plan.exports[message.region].size, lanes)
    values = message.arrays["values"]
    if values.shape != expected or values.dtype != np.float64:
        return f"values of shape {values.shape} {values.dtype}, expected {expected} float64"
    return None


def serve(settings: WorkerSettings, stop: threading.Event) -> None:
    """Run a worker until ``stop``: open the session, serve, close the session."""
    role = f"worker {settings.worker_id}"
    session = open_session(settings, role)
    via_router = None
    if settings.mode == "peer":
        via_router = partial(open_session, settings, role, "client")
    worker = RegionWorker(
        session,
        settings.keys,
        settings.worker_id,
        settings.limits,
        via_router,
        settings.peer_fallback_seconds,
    )
    try:
        worker.run(stop)
    finally:
        close(worker.session, role)
