"""The coordinator's request/reply API: submit, jobs, status, result, cancel, workers, preview.

Each action is a Zenoh query on ``{ns}/coordinator/api/{action}`` carrying a REQUEST
message; the answer is one REPLY message (``ok``, a ``reason`` when not, ``data``, and for
``result`` the job's files as byte arrays). Submitted jobs are validated again here: the
client's check is a convenience, this one is the rule.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import zenoh
from inkjet.assembly import ControlModel, build_control_model
from inkjet.config import ConfigError, ControllerConfig, JobConfig, parse_job
from inkjet.mpc.exchange import share_tile
from inkjet.mpc.share import share_bytes
from inkjet.previews import downsample
from inkjet.regions import cuts
from inkjet.runtime.keys import ADMIN, DEFAULT_USER
from inkjet.runtime.messages import TERMINAL, Kind, ReplyBody, RequestBody
from inkjet.runtime.session import SessionSettings
from inkjet.runtime.wire import Message, ProtocolError, decode, encode
from inkjet.tiling import Tiling, deal, tiling_refusal

from inkjet_coordinator.assign import regions_of
from inkjet_coordinator.jobstore import JobState, JobStore
from inkjet_coordinator.membership import Membership
from inkjet_coordinator.solver import COORDINATOR

log = logging.getLogger("inkjet.coordinator.api")
CLUSTER_CONTROLLERS = ("dmpc", "ol")
PREVIEW_MAPS = ("heights", "reference", "pattern")
PROCESS_BASE_GB = 0.35
"""A worker's memory before any job: interpreter, numpy, scipy, numba, Zenoh."""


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
        self._queryable = session.declare_queryable(
            self.keys.coordinator_api("*", "*"), self._on_query
        )

    def close(self) -> None:
        self._queryable.undeclare()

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
        file so no reply holds the whole job (a 1000 × 1000 job's layers are ~100 MB)."""
        if body.action == "result" and body.job_id is not None:
            state = self.store.get(body.job_id)
            if state is not None and self._may(user, state):
                paths = self.store.result_files(state.id)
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
            return self._submit(body.config, user)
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
            return self._preview(state)
        return self._cancel(state.id, state.status)

    def _preview(self, state: JobState) -> Message:
        """The newest stored layer's maps, downsampled, and every stored layer's figures:
        what a viewer shows of a job without fetching its result."""
        config = self.store.config(state.id)
        px, py = config.controller.regions
        history = [s for c in state.controllers for s in self.store.layer_stats(state.id, c)]
        bed = {
            "job": state.model_dump(),
            "history": history,
            "grid": [config.grid.nx, config.grid.ny],
            "regions": [
                [*x, *y] for y in cuts(config.grid.ny, py) for x in cuts(config.grid.nx, px)
            ],
        }
        if not history:
            return reply(True, controller=None, layer=None, **bed)
        newest = history[-1]
        controller, layer = str(newest["controller"]), int(newest["layer"])
        maps = self.store.layer_maps(state.id, controller, layer, PREVIEW_MAPS)
        arrays = {
            "heights": downsample(maps["heights"]),
            "error": downsample(maps["heights"] - maps["reference"]),
            "pattern": downsample(maps["pattern"]),
        }
        return reply(True, arrays=arrays, controller=controller, layer=layer, **bed)

    def _submit(self, config: dict | None, user: str) -> Message:
        try:
            job = parse_job(config)
        except ConfigError as err:
            return reply(False, f"invalid job:\n{err}")
        refusal = self._refusal(job)
        if refusal:
            return reply(False, refusal)
        state = self.store.create(job, user)
        log.info(
            "job %s queued for %s (%s, %d×%d, %d layers)",
            state.id,
            user,
            job.controller.kind,
            job.grid.nx,
            job.grid.ny,
            job.part.layers,
        )
        self.runner.wakeup.set()
        return reply(True, job_id=state.id, layers=state.layers * len(state.controllers))

    def _refusal(self, job: JobConfig) -> str:
        queued = sum(1 for state in self.store.all() if state.status == "queued")
        workers = max(1, len(self.runner.membership.live()))
        return self.admission.refusal(job, queued, workers)

    def _cancel(self, job_id: str, status: str) -> Message:
        if status in TERMINAL:
            return reply(False, f"job {job_id} is already {status}")
        if status == "queued":
            self.store.update(job_id, status="cancelled", reason="cancelled on request")
            log.info("job %s cancelled before it started", job_id)
            return reply(True, status="cancelled")
        if self.runner.cancel(job_id):
            return reply(True, status="cancelling")
        return reply(False, f"job {job_id} is {status} but not the one running")
