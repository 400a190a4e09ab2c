"""The dashboard's side of the cluster: progress as it is published, and API calls made on
a browser user's behalf.

Zenoh calls back on its own threads; :class:`Feed` hands every progress message to the
asyncio loop, where each browser's event stream picks the ones it may see. Nothing is
polled: a layer reaches the page because the coordinator published its progress.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections import defaultdict, deque
from dataclasses import dataclass, field
from typing import Any

import zenoh
from inkjet.runtime.client import Client, NoCoordinator, Refused
from inkjet.runtime.keys import Keys
from inkjet.runtime.messages import Action, Kind, ProgressBody, RequestBody
from inkjet.runtime.wire import Limits, ProtocolError, decode

log = logging.getLogger("inkjet.dashboard")

LOST_KEPT = 20
"""Workers lost that a page opened later still lists (the newest)."""


@dataclass
class JobProgress:
    """What the progress messages of one job said: the newest, each layer's figures, and
    when each count of layers done was first published (epoch seconds: the coordinator
    publishes right after storing a layer), which times the layers for an ETA."""

    latest: ProgressBody
    layers: dict[int, dict[str, Any]] = field(default_factory=dict)  # by layers_done
    arrived: dict[int, float] = field(default_factory=dict)  # by layers_done

    def record(self, body: ProgressBody, at: float) -> None:
        self.latest = body
        self.arrived.setdefault(body.layers_done, at)
        if body.iterations or body.price_changes:
            self.layers[body.layers_done] = {
                "iterations": body.iterations,
                "seconds": body.seconds,
                "price_changes": body.price_changes,
            }


class Feed:
    """Progress of every job, fanned out to the browsers' streams; API calls by user."""

    def __init__(
        self, session: zenoh.Session, keys: Keys, limits: Limits, timeout: float = 30.0
    ) -> None:
        self.session, self.keys, self.limits, self.timeout = session, keys, limits, timeout
        self.client = Client(session, keys, timeout, limits)  # asks under each browser's user
        self.progress: dict[str, JobProgress] = {}
        self.loop: asyncio.AbstractEventLoop | None = None
        self.streams: set[asyncio.Queue[dict[str, Any]]] = set()
        self.seen_by: dict[str, dict[str, bool]] = defaultdict(dict)  # user → job → may see
        self.workers_changed = 0  # counts workers joining and leaving
        self.lost: deque[dict[str, Any]] = deque(maxlen=LOST_KEPT)  # newest last
        self._subscribers: list[Any] = []

    def start(self, loop: asyncio.AbstractEventLoop) -> None:
        """Subscribe to progress and to workers coming and going, handing both to ``loop``."""
        self.loop = loop
        self._subscribers = [
            self.session.declare_subscriber(self.keys.progress(), self._on_progress),
            self.session.liveliness().declare_subscriber(self.keys.workers_alive, self._on_worker),
        ]

    def close(self) -> None:
        for subscriber in self._subscribers:
            subscriber.undeclare()

    def _on_progress(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        try:
            message = decode(sample.payload.to_bytes(), self.limits)
        except ProtocolError as err:
            log.warning("dropped a message on %s: %s", key, err)
            return
        body = message.body
        if message.kind is not Kind.PROGRESS or not isinstance(body, ProgressBody):
            log.warning("dropped a %s message on %s", message.kind, key)
            return
        if key != self.keys.progress(message.job):
            log.warning("dropped progress of job %r sent on %s", message.job, key)
            return
        self._hand_over(self._record, message.job, body)

    def _on_worker(self, sample: zenoh.Sample) -> None:
        try:
            worker = self.keys.worker_of(str(sample.key_expr))
        except ProtocolError:
            worker = str(sample.key_expr)
        self._hand_over(self._worker_changed, worker, sample.kind == zenoh.SampleKind.DELETE)

    def _worker_changed(self, worker: str, gone: bool) -> None:
        """A worker joined, or its liveliness token vanished: closed, dead or cut off for a
        lease. A lost one is kept (:attr:`lost`) for pages opened later, and alerted."""
        self.workers_changed += 1
        event: dict[str, Any] = {"event": "workers", "worker": worker, "gone": gone}
        if gone:
            lost = {"worker": worker, "at": time.time()}
            self.lost.append(lost)
            log.warning("worker %s lost", worker)
            event |= lost
        self._broadcast(event)

    def _hand_over(self, callback: Any, *args: Any) -> None:
        if self.loop is not None and not self.loop.is_closed():
            self.loop.call_soon_threadsafe(callback, *args)

    def _record(self, job: str, body: ProgressBody) -> None:
        self.progress.setdefault(job, JobProgress(body)).record(body, time.time())
        self._broadcast(
            {
                "event": "progress",
                "job": job,
                "status": body.status,
                "layers_done": body.layers_done,
                "layers": body.layers,
            }
        )

    def _broadcast(self, event: dict[str, Any]) -> None:
        for stream in self.streams:
            stream.put_nowait(event)

    async def call(
        self, user: str, action: Action, job_id: str | None = None, **fields: Any
    ) -> tuple[dict[str, Any], dict[str, Any]]:
        """``action`` asked under ``user``'s name, in a worker thread; the coordinator
        applies that user's ownership. ``fields``: the request body's others (a preview's
        ``controller`` and ``layer``, a result's ``paths``). Raises :class:`Refused` or
        :class:`NoCoordinator`."""
        body = RequestBody(action=action, job_id=job_id, **fields)
        return await asyncio.to_thread(self.client.ask, body, user, "viewer")

    async def may_see(self, user: str, job: str) -> bool:
        """Whether ``user`` may see ``job``: asked once, as that user, then remembered."""
        known = self.seen_by[user].get(job)
        if known is None:
            try:
                await self.call(user, "status", job)
                known = True
            except Refused:
                known = False
            except NoCoordinator:
                return False  # not remembered: ask again when the coordinator is back
            self.seen_by[user][job] = known
        return known
