"""The region worker: holds some regions of a job and runs their share of Algorithm 1.

Per iteration s and held region j (all arithmetic is :class:`RegionStep`'s, in the order
:meth:`DistributedMPC.solve` uses, so the results are the same to the last bit):

1. with λ^s of every region in j's price halo (own, and neighbours' price messages),
   x_j = local minimum; publish the x_j entries neighbours' gradients read;
2. with x^s of j's primal halo, ∇g_j and the partial sums; publish the sums;
3. on the coordinator's step γ^s: λ_j ← λ_j + γ^s ∇g_j; publish the λ_j entries neighbours
   read (iteration s+1), or, if told to stop, the final u_0 part of x_j and λ_j.

A worker is event driven: one thread takes decoded messages off a queue and advances every
held region as far as the messages allow, so a worker can hold any number of regions.
"""

from __future__ import annotations

import logging
import queue
import threading
import uuid
from dataclasses import dataclass, field
from enum import Enum

import numpy as np
import zenoh
from pydantic import Field

from inkjet.assembly import ControlModel, build_control_model
from inkjet.config import ConfigError, JobConfig, parse_job
from inkjet.mpc.dmpc import RegionStep
from inkjet.mpc.problem import LayerData
from inkjet.runtime.halo import HaloPlan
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

log = logging.getLogger("inkjet.worker")


class WorkerSettings(SessionSettings):
    """Region worker settings (flags or INKJET_* variables)."""

    worker_id: str = Field(
        default_factory=lambda: f"worker-{uuid.uuid4().hex[:8]}",
        pattern=NAME_PATTERN,
        description="Unique id of this worker (env INKJET_WORKER_ID; default: random)",
    )


class Phase(Enum):
    PRICES = "waiting for halo prices"
    PRIMAL = "waiting for halo primal values"
    STEP = "waiting for the step size"
    DONE = "done"


@dataclass
class RegionSolve:
    """Where one held region is in the current solve attempt."""

    step: RegionStep
    prices: np.ndarray  # λ_j, indexed like step.rows
    iteration: int = 1
    phase: Phase = Phase.PRICES
    x: np.ndarray = field(default_factory=lambda: np.empty(0))
    gradient: np.ndarray = field(default_factory=lambda: np.empty(0))


@dataclass
class HeldJob:
    """One job's model and the regions of it this worker holds."""

    job: str
    raw: dict  # the config as assigned, to notice a different job under the same id
    config: JobConfig
    model: ControlModel
    plan: HaloPlan
    epoch: int = -1
    steps: dict[int, RegionStep] = field(default_factory=dict)
    subscribers: list = field(default_factory=list)
    subscribed: list[str] = field(default_factory=list)  # their keys
    solve: SolveId | None = None
    solves: dict[int, RegionSolve] = field(default_factory=dict)
    inbox: Inbox = field(init=False)


class RegionWorker:
    """Event loop of one worker process."""

    def __init__(
        self, session: zenoh.Session, keys: Keys, worker_id: str, limits: Limits = DEFAULT_LIMITS
    ) -> None:
        self.session, self.keys, self.id, self.limits = session, keys, worker_id, limits
        self.events: queue.Queue[tuple[str, bytes]] = queue.Queue()
        self.held: HeldJob | None = None

    def _enqueue(self, sample: zenoh.Sample) -> None:
        self.events.put((str(sample.key_expr), sample.payload.to_bytes()))

    def run(self, stop: threading.Event) -> None:
        """Serve until ``stop`` is set; the liveliness token is the coordinator's view of us."""
        assign = self.session.declare_subscriber(self.keys.assign(self.id), self._enqueue)
        token = self.session.liveliness().declare_token(self.keys.worker_alive(self.id))
        log.info("worker %s ready for assignments", self.id)
        try:
            while not stop.is_set():
                try:
                    key, frame = self.events.get(timeout=0.2)
                except queue.Empty:
                    continue
                self.handle(key, frame)
        finally:
            token.undeclare()
            assign.undeclare()
            self._release()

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
        self._hold(held, body.regions)

    def _load(self, job: str, body: AssignBody) -> HeldJob | None:
        """Build the job's model (the same one every process builds from the config)."""
        log.info("building the model of job %s", job)
        try:
            config = parse_job(body.config)
            model = build_control_model(config)
        except (ConfigError, ValueError) as err:
            log.error("cannot build job %s: %s", job, err)
            for region in body.regions:
                self._send(
                    Message(
                        Kind.READY,
                        job=job,
                        region=region,
                        sender=self.id,
                        body=ReadyBody(epoch=body.epoch, factors=(0.0, 0.0, 0.0), error=str(err)),
                    )
                )
            return None
        held = HeldJob(
            job, body.config, config, model, HaloPlan.build(model.problem, model.regions)
        )
        held.inbox = Inbox(job, lambda m: _check_values(held, m))
        self.held = held
        return held

    def _hold(self, held: HeldJob, regions: list[int]) -> None:
        """Hold exactly ``regions`` from now on, and tell the coordinator they are ready."""
        count = len(held.model.regions)
        bad = [r for r in regions if not 0 <= r < count]
        if bad:
            log.error(
                "assignment of job %s names regions %s outside 0…%d", held.job, bad, count - 1
            )
            return
        held.steps = {r: held.steps.get(r) or self._build_step(held, r) for r in regions}
        held.solve, held.solves = None, {}
        self._subscribe(held)
        for region, step in held.steps.items():
            self._send(
                Message(
                    Kind.READY,
                    job=held.job,
                    region=region,
                    sender=self.id,
                    body=ReadyBody(epoch=held.epoch, factors=step.lipschitz_factors()),
                )
            )
        log.info("job %s epoch %d: holding regions %s", held.job, held.epoch, regions)

    @staticmethod
    def _build_step(held: HeldJob, region: int) -> RegionStep:
        step = RegionStep.build(
            held.model.problem, held.model.regions[region], held.config.controller.local_solver
        )
        index = held.plan.regions[region]
        if not (
            np.array_equal(step.price_halo, index.price_halo)
            and np.array_equal(step.primal_halo, index.primal_halo)
        ):
            raise RuntimeError(f"region {region}: halo plan and RegionStep disagree")
        return step

    def _subscribe(self, held: HeldJob) -> None:
        """Listen to the starts of our regions, the steps, and the neighbours we read."""
        mine = set(held.steps)
        prices = {p for j in mine for p in held.plan.price_sources(j)} - mine
        primals = {p for j in mine for p in held.plan.primal_sources(j)} - mine
        keys = [self.keys.layer_key(Kind.STEP, held.job)]
        keys += [self.keys.layer_key(Kind.START, held.job, "*", j) for j in sorted(mine)]
        keys += [self.keys.layer_key(Kind.PRICE, held.job, "*", p) for p in sorted(prices)]
        keys += [self.keys.layer_key(Kind.PRIMAL, held.job, "*", p) for p in sorted(primals)]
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
        assert isinstance(body, StartBody)
        j, solve = message.region, SolveId.of(message)
        if j not in held.steps or body.epoch != held.epoch:
            log.warning(
                "dropped %s: region %d epoch %d is not held here (epoch %d, regions %s)",
                message.describe(),
                j,
                body.epoch,
                held.epoch,
                sorted(held.steps),
            )
            return
        if held.solve is not None and solve < held.solve:
            log.warning("dropped %s: late, now in %s", message.describe(), held.solve)
            return
        if held.solve is None or solve > held.solve:
            held.solve, held.solves = solve, {}
            held.inbox.begin(solve)
        if j in held.solves:
            log.warning("dropped %s: duplicate start", message.describe())
            return
        step, index = held.steps[j], held.plan.regions[j]
        z, c, prices = (message.arrays[k] for k in ("z", "c", "prices"))
        if (
            z.shape != index.rows.shape
            or c.shape != index.columns.shape
            or (prices.shape != index.rows.shape)
        ):
            log.warning("dropped %s: arrays of the wrong size", message.describe())
            return
        problem = held.model.problem
        full_z, full_c = np.zeros(problem.horizon * problem.n), np.zeros(problem.n_variables)
        full_z[index.rows], full_c[index.columns] = z, c
        step.start_layer(LayerData(z=full_z, c=full_c, constant=0.0))
        held.solves[j] = RegionSolve(step, prices)
        self._send_values(held, Kind.PRICE, j, 1, held.plan.price_values(j, prices))

    def _advance(self, held: HeldJob) -> None:
        """Move every region on as far as the messages that are here allow."""
        moved = True
        while moved:
            moved = False
            for j, solve in held.solves.items():
                moved |= self._advance_region(held, j, solve)
        if held.solves:
            floor = min((held.solves[j].iteration if j in held.solves else 1) for j in held.steps)
            held.inbox.advance(floor)

    def _advance_region(self, held: HeldJob, j: int, rs: RegionSolve) -> bool:
        s, plan = rs.iteration, held.plan
        if rs.phase is Phase.PRICES:
            values = self._gathered(held, Kind.PRICE, plan.price_sources(j), s)
            if values is None:
                return False
            values[j] = rs.prices
            halo = plan.price_gather[j].fill(len(plan.regions[j].price_halo), values)
            rs.x = rs.step.local_minimum(halo)
            rs.phase = Phase.PRIMAL
            self._send_values(held, Kind.PRIMAL, j, s, plan.primal_values(j, rs.x))
            return True
        if rs.phase is Phase.PRIMAL:
            values = self._gathered(held, Kind.PRIMAL, plan.primal_sources(j), s)
            if values is None:
                return False
            values[j] = rs.x
            rs.gradient = rs.step.gradient(
                plan.primal_gather[j].fill(len(plan.regions[j].primal_halo), values)
            )
            sums = rs.step.partial_sums(rs.gradient, rs.prices)
            rs.phase = Phase.STEP
            self._send(self._solve_message(held, Kind.SUMS, j, s, {"sums": sums.as_array()}))
            return True
        if rs.phase is Phase.STEP:
            step = held.inbox.get(Kind.STEP, -1, s)
            if step is None:
                return False
            body = step.body
            assert isinstance(body, StepBody)
            rs.prices = rs.prices + body.gamma * rs.gradient  # a new array: the step keeps the old
            if body.stop:
                rs.phase = Phase.DONE
                u0 = rs.x.reshape(2 * held.model.problem.horizon, -1)[held.model.problem.horizon]
                self._send(
                    self._solve_message(held, Kind.FINAL, j, s, {"u0": u0, "prices": rs.prices})
                )
                log.info(
                    "job %s %s region %d: done after %d iterations", held.job, held.solve, j, s
                )
            else:
                rs.iteration, rs.phase = s + 1, Phase.PRICES
                self._send_values(held, Kind.PRICE, j, s + 1, plan.price_values(j, rs.prices))
            return True
        return False

    @staticmethod
    def _gathered(
        held: HeldJob, kind: Kind, sources: list[int], s: int
    ) -> dict[int, np.ndarray] | None:
        values = {}
        for p in sources:
            message = held.inbox.get(kind, p, s)
            if message is None:
                return None
            values[p] = message.arrays["values"]
        return values

    def _solve_message(
        self, held: HeldJob, kind: Kind, region: int, iteration: int, arrays: dict[str, np.ndarray]
    ) -> Message:
        assert held.solve is not None
        return Message(
            kind,
            job=held.job,
            layer=held.solve.layer,
            attempt=held.solve.attempt,
            iteration=iteration,
            region=region,
            sender=self.id,
            arrays=arrays,
        )

    def _send_values(
        self, held: HeldJob, kind: Kind, region: int, iteration: int, values: np.ndarray
    ) -> None:
        """Publish a price or primal message (if another worker reads it) and keep it for our
        own regions."""
        message = self._solve_message(held, kind, region, iteration, {"values": values})
        readers = held.plan.price_readers if kind is Kind.PRICE else held.plan.primal_readers
        if not readers[region] <= held.steps.keys():
            self._send(message)
        held.inbox.offer(message)

    def _send(self, message: Message) -> None:
        if message.kind is Kind.READY:
            key = self.keys.ready(message.job, message.region)
        else:
            key = self.keys.layer_key(message.kind, message.job, message.layer, message.region)
        publish(self.session, key, message)


def _check_values(held: HeldJob, message: Message) -> str | None:
    """A price or primal message must have exactly the length of its region's export."""
    if message.kind is Kind.STEP:
        return None
    count = len(held.plan.regions)
    if not 0 <= message.region < count:
        return f"region {message.region} does not exist (job has {count})"
    exports = held.plan.price_export if message.kind is Kind.PRICE else held.plan.primal_export
    values = message.arrays["values"]
    expected = exports[message.region].shape
    if values.shape != expected or values.dtype != np.float64:
        return f"values of shape {values.shape} {values.dtype}, expected {expected} float64"
    return None


def serve(settings: WorkerSettings, stop: threading.Event) -> None:
    """Run a worker until ``stop``: open the session, serve, close the session."""
    role = f"worker {settings.worker_id}"
    session = open_session(settings, role)
    try:
        RegionWorker(session, settings.keys, settings.worker_id, settings.limits).run(stop)
    finally:
        close(session, role)
