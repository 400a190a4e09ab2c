"""The region worker: holds a share of a job (some of its regions) and runs its part of Alg. 1.

A worker builds only its share: the sweeps over the share's tile and the halo, never the
whole grid's model. The algorithm is :class:`inkjet.mpc.algorithm.ShareRun`, the same one
``inkjet print`` runs in one process, and its link calls become the messages of
:mod:`inkjet.mpc.links`: the worker reads them from its inbox and publishes what the
run sends. A worker runs its share as a :class:`~inkjet.mpc.team.Team`: its regions
split into up to ``threads`` members, one a core, whose halos stay in memory.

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
from typing import Any, ClassVar

import numpy as np
import zenoh
from inkjet.config import ConfigError, JobConfig, parse_job
from inkjet.model.library import DropletLibraryError
from inkjet.model.regions import Region
from inkjet.model.tiles import Tile
from inkjet.mpc.algorithm import Phase, advance_all
from inkjet.mpc.exchange import ExchangePlan, ShareExchange
from inkjet.mpc.job_model import ControlModel, build_control_model
from inkjet.mpc.links import MessageShareLink, Outbox, shape_error
from inkjet.mpc.settings import DMPCSettings
from inkjet.mpc.share import Share
from inkjet.mpc.team import MIN_MEMBER_NODES, Team, TeamRun
from inkjet.resources import available_cores
from inkjet.runtime.inbox import Inbox, SolveId
from inkjet.runtime.keys import Keys, decode_job_sample
from inkjet.runtime.messages import NAME_PATTERN, AssignBody, Kind, ReadyBody, StartBody
from inkjet.runtime.session import SessionSettings, close, open_session, publish_message
from inkjet.runtime.wire import DEFAULT_LIMITS, Limits, Message, ProtocolError, decode
from pydantic import Field, field_validator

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
    threads: int = Field(
        default_factory=available_cores,
        ge=1,
        description="Threads the worker runs its share on, each a part of its regions "
        "(env INKJET_THREADS; default: the cores this process may use)",
    )

    thread_nodes: int = Field(
        MIN_MEMBER_NODES,
        ge=1,
        description="The fewest own nodes a thread takes: a smaller share runs on fewer "
        "threads, as their hand-offs would cost more than they save (env INKJET_THREAD_NODES)",
    )

    @field_validator("threads")
    @classmethod
    def _within_the_cores(cls, threads: int) -> int:
        cores = available_cores()
        if threads > cores:
            raise ValueError(f"{threads} threads is more than the {cores} cores this worker has")
        return threads


@dataclass(frozen=True)
class LoadedJob:
    """A job's config and cheap model (grid, path, part, regions): kept across reassignments."""

    job: str
    raw: dict[str, Any]  # the config as assigned, to notice a different job under the same id
    config: JobConfig
    model: ControlModel


@dataclass(frozen=True)
class Solve:
    """The solve attempt this worker is in, and its share's run of Algorithm 1."""

    id: SolveId
    run: TeamRun


@dataclass
class HeldJob:
    """This worker's share of a job under one assignment, complete once it exists."""

    loaded: LoadedJob
    epoch: int
    plan: ExchangePlan
    index: int  # of our share in plan.shares
    team: Team
    exchange: ShareExchange  # our part of the plan
    solve: Solve | None = None
    inbox: Inbox = field(init=False)

    def __post_init__(self) -> None:
        self.inbox = Inbox(self.job, self._check)

    @property
    def job(self) -> str:
        return self.loaded.job

    @property
    def model(self) -> ControlModel:
        return self.loaded.model

    @property
    def lead(self) -> int:
        """The region that names our share in ready, sums and final messages."""
        return self.plan.lead(self.index)

    def begin(self, solve: SolveId) -> None:
        """Start a new run of our share for ``solve``, forgetting older solves' messages."""
        model = self.model

        def on_tile(tile: Tile) -> tuple[np.ndarray, np.ndarray]:
            return model.references(solve.layer, tile), model.input_references(
                solve.layer, tile.nodes
            )

        self.solve = Solve(solve, TeamRun(self.team, on_tile))
        self.inbox.begin(solve)

    def _check(self, message: Message) -> str | None:
        """A start or gradient message must have exactly its region's sizes."""
        big_n, j = self.model.qp.horizon, message.region
        if message.kind is Kind.STEP:
            return None
        if not 0 <= j < len(self.plan.regions):
            return f"region {j} does not exist"
        if message.kind is Kind.START:
            nodes = self.plan.regions[j].nodes.size
            return shape_error(message, (nodes,), (nodes, big_n))
        return shape_error(message, (self.plan.exports[j].size, big_n))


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
        threads: int = 1,
        thread_nodes: int = MIN_MEMBER_NODES,
    ) -> None:
        """``via_router`` opens a client session: given to a peer, which falls back to it
        when no halo value has come from its neighbours for ``fallback_seconds``.
        ``threads``: the most members the worker splits its share into, none with fewer
        than ``thread_nodes`` own nodes."""
        self.session, self.keys, self.id, self.limits = session, keys, worker_id, limits
        self.via_router, self.fallback_seconds = via_router, fallback_seconds
        self.threads, self.thread_nodes = threads, thread_nodes
        self.events: queue.Queue[tuple[str, bytes]] = queue.Queue()
        self.held: HeldJob | None = None
        # the assignment subscriber and the liveliness token
        self._declared: list[zenoh.Subscriber[None] | zenoh.LivelinessToken] = []
        self._subscribed: dict[str, zenoh.Subscriber[None]] = {}  # the held job's keys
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
        solve = self.held.solve if self.held else None
        return (
            self.via_router is not None
            and solve is not None
            and solve.run.phase is Phase.GRADIENTS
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
        self._unsubscribe()
        self.session.close()
        self.session, self.via_router = self.via_router(), None
        if self.held is not None:
            self.held.solve = None
            self._subscribe(self.held)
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
        if held is None or message.job != held.job:
            log.warning(
                "dropped %s: foreign, this worker holds %s",
                message.describe(),
                held.job if held else "no job",
            )
            return
        if message.kind is Kind.START:
            self._on_start(held, message)
        elif message.kind in (Kind.GRADIENT, Kind.STEP):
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
        if held is not None and (held.job != message.job or held.loaded.raw != body.config):
            self._release()
            held = None
        if not body.regions:
            self._release()
            log.info("released job %s", message.job)
            return
        loaded = held.loaded if held is not None else self._load(message.job, body)
        if loaded is None:
            return
        self._hold(loaded, body)

    def _refuse(self, job: str, body: AssignBody, reason: str) -> None:
        log.error("cannot hold regions %s of job %s: %s", body.regions, job, reason)
        self._send_ready(job, min(body.regions), body.epoch, (0.0, 0.0, 0.0), reason)

    def _send_ready(
        self,
        job: str,
        lead: int,
        epoch: int,
        factors: tuple[float, float, float],
        error: str = "",
    ) -> None:
        message = Message(
            Kind.READY,
            job=job,
            region=lead,
            sender=self.id,
            body=ReadyBody(epoch=epoch, factors=factors, error=error),
        )
        publish_message(self.session, self.keys, message)

    def _load(self, job: str, body: AssignBody) -> LoadedJob | None:
        """Read the job: grid, path, part, regions and model droplet (cheap at any size)."""
        try:
            config = parse_job(body.config)
            return LoadedJob(job, body.config, config, build_control_model(config))
        except (ConfigError, DropletLibraryError, ValueError) as err:
            self._refuse(job, body, str(err))
            return None

    def _hold(self, loaded: LoadedJob, body: AssignBody) -> None:
        """Hold exactly ``body.regions`` from now on, and tell the coordinator they are ready."""
        model = loaded.model
        try:
            plan = ExchangePlan.build(model.grid, model.regions, body.shares, model.halo)
            index = plan.shares.index(sorted(body.regions))
        except ValueError:
            self._refuse(
                loaded.job,
                body,
                f"regions {body.regions} are not one of the shares {body.shares}",
            )
            return
        team = self._team_for(loaded, plan, index)
        held = HeldJob(loaded, body.epoch, plan, index, team, plan.view(index, team.nodes))
        self.held = held
        self._subscribe(held)
        self._send_ready(held.job, held.lead, held.epoch, team.lipschitz_factors())
        log.info(
            "job %s epoch %d: holding %d regions (%d … %d) on %d thread(s)",
            held.job,
            held.epoch,
            len(body.regions),
            min(body.regions),
            max(body.regions),
            team.threads,
        )

    def _team_for(self, loaded: LoadedJob, plan: ExchangePlan, index: int) -> Team:
        """The team of ``plan``'s share ``index``: its members' shares are taken from the
        team held already where their regions and tiles are the same (their sweeps are most
        of a worker's set-up), else built."""
        model = loaded.model
        settings = DMPCSettings.of(loaded.config.controller)

        def make_share(regions: list[Region], tile: Tile) -> Share:
            log.info(
                "job %s: building the share of %d regions (%d … %d), tile rows %d–%d × "
                "columns %d–%d (%d nodes)",
                loaded.job,
                len(regions),
                regions[0].index,
                regions[-1].index,
                *tile.y_range,
                *tile.x_range,
                tile.n,
            )
            return Share(
                model.qp, regions, model.operator(tile), settings.local_solver, settings.dual_step
            )

        held = self.held
        team = Team(
            model.grid, plan, index, model.halo, self.threads, make_share, self.thread_nodes,
            reuse=held.team if held is not None else None,
        )  # fmt: skip
        if held is not None:
            held.team.close()
        return team

    def _subscribe(self, held: HeldJob) -> None:
        """Listen to the steps and to the starts and exports of every region the tile reaches."""
        sources = held.exchange.sources
        mine = held.plan.shares[held.index]
        keys = [self.keys.layer_key(Kind.STEP, held.job)]
        keys += [self.keys.layer_key(Kind.START, held.job, "*", j) for j in sorted(mine + sources)]
        keys += [self.keys.layer_key(Kind.GRADIENT, held.job, "*", p) for p in sources]
        for key in set(self._subscribed) - set(keys):
            self._subscribed.pop(key).undeclare()
        for key in keys:
            if key not in self._subscribed:
                self._subscribed[key] = self.session.declare_subscriber(key, self._enqueue)

    def _unsubscribe(self) -> None:
        for subscriber in self._subscribed.values():
            subscriber.undeclare()
        self._subscribed = {}

    def _release(self) -> None:
        self._unsubscribe()
        if self.held is not None:
            self.held.team.close()
        self.held = None

    # -- solving ----------------------------------------------------------------------------

    def _on_start(self, held: HeldJob, message: Message) -> None:
        body = message.body
        assert isinstance(body, StartBody)  # the protocol's table fixes each kind's body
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
        current = held.solve.id if held.solve else None
        if current is not None and solve < current:
            log.warning("dropped %s: late, now in %s", message.describe(), current)
            return
        if current is None or solve > current:
            held.begin(solve)
        held.inbox.offer(message)  # duplicates and sizes are the inbox's to refuse

    def _advance(self, held: HeldJob) -> None:
        """Move the share on as far as the messages that are here allow."""
        if held.solve is None:
            return
        run = held.solve.run
        send = partial(publish_message, self.session, self.keys)
        outbox = Outbox(send, held.job, held.solve.id, self.id)
        link, was_done = MessageShareLink(outbox, held.inbox), run.done
        if advance_all(run, link):
            self._moved = time.monotonic()
        if run.done and not was_done:
            log.info(
                "job %s %s: share done after %d iterations",
                held.job,
                held.solve.id,
                run.iteration,
            )
        held.inbox.advance(run.iteration)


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
        settings.threads,
        settings.thread_nodes,
    )
    try:
        worker.run(stop)
    finally:
        close(worker.session, role)
