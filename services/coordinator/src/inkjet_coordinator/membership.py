"""Which workers are alive, from their Zenoh liveliness tokens.

A worker declares ``{ns}/workers/{id}`` while its session is open. The token disappears
when the worker closes its session, when its process dies (the router sees the link drop)
or when it falls silent for longer than the lease — so a hung worker is noticed too.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass

import zenoh
from inkjet.runtime.keys import Keys
from inkjet.runtime.wire import ProtocolError

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class WorkerChange:
    """A worker appeared (``alive``) or disappeared."""

    worker: str
    alive: bool


class Membership:
    """The live worker set, kept current by a liveliness subscriber with history."""

    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        notify: Callable[[WorkerChange], None] | None = None,
    ) -> None:
        self._keys = keys
        self._lock = threading.Lock()
        self._live: set[str] = set()
        self.notify = notify  # called (from a Zenoh thread) on every change
        self._subscriber = session.liveliness().declare_subscriber(
            keys.workers_alive, self._on_sample, history=True
        )

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            worker = self._keys.worker_of(str(sample.key_expr))
        except ProtocolError as err:
            log.warning("ignored liveliness token: %s", err)
            return
        alive = sample.kind == zenoh.SampleKind.PUT
        with self._lock:
            changed = (worker in self._live) != alive
            if alive:
                self._live.add(worker)
            else:
                self._live.discard(worker)
        if changed:
            log.info("worker %s %s", worker, "joined" if alive else "is gone")
            if self.notify:
                self.notify(WorkerChange(worker, alive))

    def live(self) -> list[str]:
        """Live worker ids, sorted (so assignments are deterministic)."""
        with self._lock:
            return sorted(self._live)

    def close(self) -> None:
        self._subscriber.undeclare()
