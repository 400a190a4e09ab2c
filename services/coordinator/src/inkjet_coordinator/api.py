"""The coordinator's request/reply API: submit, jobs, status, result, cancel, workers, preview.

Each action is a Zenoh query on ``{ns}/coordinator/api/{action}`` carrying a REQUEST
message; the answer is one REPLY message (``ok``, a ``reason`` when not, ``data``, and for
``result`` the job's files as byte arrays). Submitted jobs are validated again here: the
client's check is a convenience, this one is the rule.

Admitting a job (building its model and tiling to check the memory it needs) takes from
milliseconds to seconds, so submissions are admitted one at a time on a thread of their
own and answered from there; every other call is answered at once meanwhile, and a job
being admitted is listed with the status ``admitting``. A submit's ``request_id`` makes it
idempotent: asked again, it answers with the first request's job or refusal.
"""

from __future__ import annotations

import logging
import queue
import threading
from collections import OrderedDict
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import zenoh
from inkjet.config import ConfigError, ControllerConfig, JobConfig, parse_job
from inkjet.model.regions import cuts
from inkjet.model.tiling import Tiling, deal, tiling_refusal
from inkjet.mpc.exchange import share_tile
from inkjet.mpc.job_model import ControlModel, build_control_model
from inkjet.printing.previews import downsample
from inkjet.resources import share_bytes
from inkjet.runtime.keys import ADMIN, DEFAULT_USER
from inkjet.runtime.messages import TERMINAL, JobStatus, Kind, ReplyBody, RequestBody
from inkjet.runtime.session import SessionSettings
from inkjet.runtime.wire import Message, ProtocolError, decode, encode

from inkjet_coordinator.assign import regions_of
from inkjet_coordinator.jobstore import JobState, JobStore, now
from inkjet_coordinator.membership import Membership
from inkjet_coordinator.solver import COORDINATOR

log = logging.getLogger("inkjet.coordinator.api")
CLUSTER_CONTROLLERS = ("dmpc", "ol")
PREVIEW_MAPS = ("heights", "reference", "pattern")
PROCESS_BASE_GB = 0.35
"""A worker's memory before any job: interpreter, numpy, scipy, the kernels, Zenoh."""
REMEMBERED_REFUSALS = 1000
"""Refused submissions whose answer a repeated request id gets again, newest kept."""


def worker_memory_gb(job: JobConfig, workers: int, model: ControlModel | None = None) -> float:
    """Estimated peak memory of the worker with the largest tile (with its halo) when
    ``workers`` workers hold ``job``, as the coordinator would assign it."""
    model = model or build_control_model(job)
    largest = max(
        share_tile(model.grid, [model.regions[j] for j in share], model.halo).n
        for share in deal(model.tiles(workers), workers)
    )
    return PROCESS_BASE_GB + share_bytes(largest, job.controller.horizon) / 2**30


def controller_refusal(controller: ControllerConfig) -> str:
    """Why the cluster does not run ``controller``, or "" if it does."""
    if controller.kind in CLUSTER_CONTROLLERS:
        return ""
    runs = f"the cluster runs {' and '.join(CLUSTER_CONTROLLERS)}"
    if controller.kind == "custom":
        return (
            f"controller.kind 'custom' (controller.class {controller.controller_class!r}): "
            f"{runs}; a controller class of your own runs in one process, the one that "
            "imports it: print it with `inkjet print`"
        )
    return (
        f"controller.kind {controller.kind!r}: {runs}; print {controller.kind} in one process "
        "with `inkjet print`"
    )


def stored_layer(
    state: JobState, history: list[dict[str, Any]], controller: str | None, layer: int | None
) -> tuple[str, int]:
    """The (controller, layer) of ``state``'s job a preview asked for: ``controller`` (None:
    the newest stored layer's) and its ``layer`` (None: its newest). :class:`LookupError`,
    saying what is stored, when that layer is not."""
    if controller is not None and controller not in state.controllers:
        raise LookupError(
            f"no {controller} layers in job {state.id}: it prints {', '.join(state.controllers)}"
        )
    if controller is None:
        if not history:
            raise LookupError(f"no layer of job {state.id} is stored yet")
        controller = str(history[-1]["controller"])
    stored = sum(1 for s in history if s["controller"] == controller)
    if stored == 0:
        raise LookupError(f"no {controller} layer of job {state.id} is stored yet")
    if layer is not None and layer >= stored:
        raise LookupError(
            f"no {controller} layer {layer} in job {state.id}: {stored} are stored, "
            f"0 to {stored - 1}"
        )
    return controller, stored - 1 if layer is None else layer


def reply(
    ok: bool, reason: str = "", arrays: dict[str, np.ndarray] | None = None, **data: Any
) -> Message:
    return Message(
        Kind.REPLY,
        sender=COORDINATOR,
        body=ReplyBody(ok=ok, reason=reason, data=data),
        arrays=arrays or {},
    )


@dataclass(frozen=True)
class Admission:
    """What a submitted job may ask for: a controller the cluster runs, nodes, a place in the
    queue, a tiling that works, memory per worker."""

    worker_memory_gb: float = 6.0
    max_nodes: int = 60_000_000  # a production tray at 600 × 300 dpi is 5.3e7
    max_queued: int = 100

    def refusal(self, job: JobConfig, queued: int, workers: int) -> str:
        """Why ``job`` is not admitted with ``queued`` jobs waiting and ``workers`` live, or ""."""
        return self.immediate_refusal(job, queued) or self.fitting_refusal(job, workers)

    def immediate_refusal(self, job: JobConfig, queued: int) -> str:
        """What refuses ``job`` without building anything: controller, size, a full queue."""
        unsupported = controller_refusal(job.controller)
        if unsupported:
            return unsupported
        nodes = job.grid.nx * job.grid.ny
        if nodes > self.max_nodes:
            return (
                f"job too large: grid {job.grid.nx} × {job.grid.ny} is {nodes:,} nodes, above "
                f"the limit of {self.max_nodes:,} (coordinator setting max_nodes)"
            )
        if queued >= self.max_queued:
            return (
                f"queue full: {queued} jobs are waiting, the limit is {self.max_queued} "
                "(coordinator setting max_queued); submit again when one has started"
            )
        return ""

    def fitting_refusal(self, job: JobConfig, workers: int) -> str:
        """Whether ``job``'s tiling works and fits ``workers`` workers' memory: builds its model."""
        if job.controller.kind != "dmpc":
            return ""
        model = build_control_model(job)
        if job.controller.tiles is not None:
            refusal = tiling_refusal(model.region_grid, Tiling(*job.controller.tiles), model.halo)
            if refusal:
                return refusal
        need = worker_memory_gb(job, workers, model)
        if need <= self.worker_memory_gb:
            return ""
        return (
            f"job too large for this cluster: each of its {workers} workers would need about "
            f"{need:.1f} GB for grid {job.grid.nx} × {job.grid.ny} with horizon N = "
            f"{job.controller.horizon}, above the limit of {self.worker_memory_gb:g} GB per "
            "worker (coordinator setting worker_memory_gb); add workers or shrink the job"
        )


class Runner(Protocol):
    """What the API needs of the job runner, which owns the queue's layer loop."""

    current: str | None  # the job being run
    wakeup: threading.Event  # set when a job is queued
    membership: Membership

    def assignment(self) -> dict[int, str]: ...

    def cancel(self, job_id: str) -> bool: ...

    def progress(self, state: JobState, status: JobStatus, message: str) -> None: ...


@dataclass(frozen=True)
class Submission:
    """A submit waiting for the admission thread, and where its answer goes (``query`` None:
    a job stored as admitting when the coordinator last stopped, ``job_id``)."""

    query: zenoh.Query | None
    key: str
    body: RequestBody | None
    user: str
    job_id: str | None = None


class CoordinatorApi:
    """Answers API queries from Zenoh threads; the job store does the locking."""

    def __init__(
        self,
        session: zenoh.Session,
        settings: SessionSettings,
        store: JobStore,
        runner: Runner,
        admission: Admission | None = None,
    ) -> None:
        self.keys, self.limits, self.store, self.runner = (
            settings.keys,
            settings.limits,
            store,
            runner,
        )
        self.admission = admission or Admission()
        self._submissions: queue.Queue[Submission | None] = queue.Queue()
        self._refused: OrderedDict[tuple[str, str], str] = OrderedDict()
        for state in store.all():  # admitting when the coordinator stopped: admit again
            if state.status == "admitting":
                self._submissions.put(Submission(None, "", None, state.owner, state.id))
        self._admitter = threading.Thread(target=self._admit, name="admission", daemon=True)
        self._admitter.start()
        self._queryable = session.declare_queryable(
            self.keys.coordinator_api("*", "*"), self._on_query
        )

    def close(self) -> None:
        self._queryable.undeclare()
        self._submissions.put(None)
        self._admitter.join(timeout=10.0)

    def _on_query(self, query: zenoh.Query) -> None:
        key = str(query.key_expr)
        try:
            request = decode(query.payload.to_bytes() if query.payload else b"", self.limits)
            body = request.body
            if request.kind is not Kind.REQUEST or not isinstance(body, RequestBody):
                raise ProtocolError(f"{request.kind} is not a request")
            user = self.keys.user_of(key)
            if key != self.keys.coordinator_api(user, body.action):
                raise ProtocolError(f"action {body.action!r} asked on {key}")
            if body.action == "submit" and self._earlier_submission(body, user) is None:
                self._submissions.put(Submission(query, key, body, user))  # answered there
                return
            answers = self.handle(body, user)
            for answer in answers:  # one reply, or one per file of a result
                query.reply(key, encode(answer))
            return
        except ProtocolError as err:
            log.warning("refused a request on %s: %s", key, err)
            answer = reply(False, f"malformed request: {err}")
        except Exception as err:  # an API bug must answer, not leave the client waiting
            log.exception("request on %s failed", key)
            answer = reply(False, f"coordinator error: {err}")
        query.reply(key, encode(answer))

    def handle(self, body: RequestBody, user: str = DEFAULT_USER) -> Iterator[Message]:
        """The replies to ``user``'s request: one, except for ``result``, which sends one per
        file (of ``paths``, if given) so no reply holds the whole job (a 1000 × 1000 job's
        layers are ~100 MB)."""
        if body.action == "result" and body.job_id is not None:
            state = self.store.get(body.job_id)
            if state is not None and self._may(user, state):
                paths = self.store.result_files(state.id)
                if body.paths is not None:  # some files only, in the result's order
                    wanted = set(body.paths)
                    missing = sorted(wanted - set(paths))
                    if missing:
                        yield reply(False, f"no file {missing[0]!r} in job {state.id}'s result")
                        return
                    paths = [path for path in paths if path in wanted]
                if not paths:
                    yield reply(True, status=state.status, files=0)
                for path in paths:
                    content = np.frombuffer(self.store.read(state.id, path), dtype=np.uint8)
                    yield reply(True, arrays={path: content}, status=state.status, files=len(paths))
                return
        yield self._answer(body, user)

    @staticmethod
    def _may(user: str, state: JobState) -> bool:
        """Only the job's owner, or the admin, may see, cancel or fetch it."""
        return user in (state.owner, ADMIN)

    def _answer(self, body: RequestBody, user: str) -> Message:
        if body.action == "submit":
            return self._earlier_submission(body, user) or self._submit(body, user)
        if body.action == "jobs":
            mine = [s.model_dump() for s in self.store.all() if self._may(user, s)]
            return reply(True, jobs=mine)
        if body.action == "workers":
            assignment = self.runner.assignment()
            live = self.runner.membership.live()
            return reply(
                True, job=self.runner.current, workers={w: regions_of(assignment, w) for w in live}
            )
        if body.job_id is None:
            return reply(False, f"{body.action} needs a job id")
        state = self.store.get(body.job_id)
        if state is None:
            return reply(False, f"no job {body.job_id!r} (see `inkjet jobs`)")
        if not self._may(user, state):
            log.warning("refused %s of job %s to user %s", body.action, state.id, user)
            return reply(False, f"job {state.id} is not yours: only its owner or {ADMIN} may")
        if body.action == "status":
            done = {c: self.store.layers_done(state.id, c) for c in state.controllers}
            return reply(True, job=state.model_dump(), layers_done=done)
        if body.action == "preview":
            return self._preview(state, body.controller, body.layer)
        return self._cancel(state.id, state.status)

    def _preview(
        self, state: JobState, controller: str | None = None, layer: int | None = None
    ) -> Message:
        """One stored layer's maps, downsampled (the newest unless ``controller`` or ``layer``
        names another), every stored layer's figures, and where the result lies and what it
        holds: what a viewer shows of a job without fetching its result."""
        config = self.store.config(state.id)
        px, py = config.controller.regions
        history = [s for c in state.controllers for s in self.store.layer_stats(state.id, c)]
        bed: dict[str, Any] = {
            "job": state.model_dump(),
            "history": history,
            "results": str(self.store.directory(state.id).resolve()),
            "result_files": self.store.result_sizes(state.id),
            "grid": [config.grid.nx, config.grid.ny],
            "regions": [
                [*x, *y] for y in cuts(config.grid.ny, py) for x in cuts(config.grid.nx, px)
            ],
        }
        if not history and controller is None and layer is None:
            return reply(True, controller=None, layer=None, **bed)
        try:
            controller, layer = stored_layer(state, history, controller, layer)
        except LookupError as missing:
            return reply(False, str(missing))
        maps = self.store.layer_maps(state.id, controller, layer, PREVIEW_MAPS)
        arrays = {
            "heights": downsample(maps["heights"]),
            "error": downsample(maps["heights"] - maps["reference"]),
            "pattern": downsample(maps["pattern"]),
        }
        return reply(True, arrays=arrays, controller=controller, layer=layer, **bed)

    def _admit(self) -> None:
        """The admission thread: each submission in turn, answered when it is decided."""
        while (submission := self._submissions.get()) is not None:
            try:
                if submission.body is None:
                    self._admit_stored(submission.user, submission.job_id)
                    continue
                answer = self._answer(submission.body, submission.user)
            except Exception as err:  # an admission bug must answer, not leave the client waiting
                log.exception("admitting a job failed")
                answer = reply(False, f"coordinator error: {err}")
            if submission.query is not None:
                submission.query.reply(submission.key, encode(answer))
                submission.query.drop()  # the query ends here, not when the next one comes

    def _earlier_submission(self, body: RequestBody, user: str) -> Message | None:
        """The answer a submit with the same ``request_id`` of ``user`` got, if one came."""
        if body.request_id is None:
            return None
        refusal = self._refused.get((user, body.request_id))
        if refusal is not None:
            return reply(False, refusal)
        for state in self.store.all():
            if state.request_id == body.request_id and state.owner == user:
                return self._submitted(state)
        return None

    @staticmethod
    def _submitted(state: JobState) -> Message:
        layers = state.layers * len(state.controllers)
        return reply(True, job_id=state.id, layers=layers, status=state.status)

    def _submit(self, body: RequestBody, user: str) -> Message:
        try:
            job = parse_job(body.config)
        except ConfigError as err:
            return self._refuse(body, user, f"invalid job:\n{err}")
        queued = sum(1 for state in self.store.all() if state.status == "queued")
        refusal = self.admission.immediate_refusal(job, queued)
        if refusal:
            return self._refuse(body, user, refusal)
        state = self.store.create(job, user, status="admitting", request_id=body.request_id)
        log.info(
            "job %s admitting for %s (%s, %d×%d, %d layers)",
            state.id,
            user,
            job.controller.kind,
            job.grid.nx,
            job.grid.ny,
            job.part.layers,
        )
        return self._decide(state, job, body)

    def _admit_stored(self, user: str, job_id: str | None) -> None:
        """Admit a job the coordinator stored as admitting before it stopped; nobody waits."""
        state = self.store.get(job_id) if job_id else None
        if state is not None and state.status == "admitting":
            body = RequestBody(action="submit", request_id=state.request_id)
            self._decide(state, self.store.config(state.id), body)

    def _decide(self, state: JobState, job: JobConfig, body: RequestBody) -> Message:
        """Queue the admitting ``state`` if ``job`` fits the cluster, else forget it."""
        workers = max(1, len(self.runner.membership.live()))
        try:
            refusal = self.admission.fitting_refusal(job, workers)
        except (ConfigError, ValueError) as err:
            refusal = f"invalid job: {err}"
        except BaseException:
            self.store.discard_admitting(state.id)
            raise
        if refusal:
            self.store.discard_admitting(state.id)
            log.info("job %s refused: %s", state.id, refusal)
            return self._refuse(body, state.owner, refusal)
        queued = self.store.update_if(state.id, "admitting", status="queued")
        if queued is None:
            return reply(False, f"job {state.id} was cancelled while it was being admitted")
        log.info("job %s queued", state.id)
        self.runner.progress(queued, "queued", "admitted")
        self.runner.wakeup.set()
        return self._submitted(queued)

    def _refuse(self, body: RequestBody, user: str, reason: str) -> Message:
        """A refusal, remembered under the request's id for a repeated request."""
        if body.request_id is not None:
            self._refused[(user, body.request_id)] = reason
            while len(self._refused) > REMEMBERED_REFUSALS:
                self._refused.popitem(last=False)
        return reply(False, reason)

    def _cancel(self, job_id: str, status: str) -> Message:
        if status in TERMINAL:
            return reply(False, f"job {job_id} is already {status}")
        if status in ("admitting", "queued"):
            cancelled = self.store.update_if(
                job_id, status, status="cancelled", reason="cancelled on request", finished=now()
            )
            if cancelled is not None:
                log.info("job %s cancelled before it started", job_id)
                return reply(True, status="cancelled")
            state = self.store.get(job_id)
            return self._cancel(job_id, state.status if state else "cancelled")
        if self.runner.cancel(job_id):
            return reply(True, status="cancelling")
        return reply(False, f"job {job_id} is {status} but not the one running")
