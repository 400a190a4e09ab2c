"""Holding iteration messages until they are used, and dropping the ones that must not be.

Messages of one job arrive from many senders in no particular order: a fast neighbour's
gradient export for iteration s+1, or the starts of the next solve attempt, can come
before this side has finished iteration s. The inbox keeps those, and drops — with a log line —
anything foreign (another job), late (an older solve or an iteration already done),
duplicated, implausibly far ahead, or of the wrong size. A dropped message can therefore
never be mixed into the wrong iteration.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass

from inkjet.runtime.messages import Kind
from inkjet.runtime.wire import Message

log = logging.getLogger(__name__)


@dataclass(frozen=True, order=True)
class SolveId:
    """One solve attempt: layers count up, and a restart within a layer bumps the attempt."""

    layer: int
    attempt: int

    @classmethod
    def of(cls, message: Message) -> SolveId:
        return cls(message.layer, message.attempt)

    def __str__(self) -> str:
        return f"layer {self.layer} attempt {self.attempt}"


Slot = tuple[SolveId, Kind, int, int]  # (solve, kind, region, iteration)
Check = Callable[[Message], str | None]
"""Returns why a message is unusable (wrong length, unknown region …), or None if it is fine."""


class Inbox:
    """Messages of the current solve (and the starts and first iteration of a newer one),
    by slot.

    A slot is (solve, kind, region, iteration). ``lookahead`` is how many iterations past
    the floor a sender can legitimately be: a share one step ahead of this side sends its
    next iteration's exports while this side still needs the current one's.
    """

    def __init__(self, job: str, check: Check, lookahead: int = 2) -> None:
        self.job = job
        self.check = check
        self.lookahead = lookahead
        self.solve: SolveId | None = None
        self.floor = 1
        self._held: dict[Slot, Message] = {}

    def begin(self, solve: SolveId) -> None:
        """Make ``solve`` current, forgetting everything of older solves."""
        self.solve, self.floor = solve, 1
        self._held = {k: m for k, m in self._held.items() if k[0] >= solve}

    def advance(self, floor: int) -> None:
        """Iterations below ``floor`` of the current solve are done: free them.

        Iteration 0 holds the solve's starts, which stay until the solve is over.
        """
        if floor <= self.floor:  # nothing newly done: asked after every arrival
            return
        self.floor = floor
        self._held = {
            k: m
            for k, m in self._held.items()
            if k[0] != self.solve or k[3] >= self.floor or k[3] == 0
        }

    def offer(self, message: Message) -> bool:
        """Keep ``message`` if it can still be used; log why not otherwise."""
        reason = self._refusal(message)
        if reason:
            log.warning("dropped %s: %s", message.describe(), reason)
            return False
        self._held[(SolveId.of(message), message.kind, message.region, message.iteration)] = message
        return True

    def get(self, kind: Kind, region: int, iteration: int) -> Message | None:
        """The message in this slot of the current solve, or None if it has not arrived.

        Slots stay until :meth:`advance` passes them (several regions may read one message),
        so a repeat of a used message is still recognised as a duplicate.
        """
        if self.solve is None:
            return None
        return self._held.get((self.solve, kind, region, iteration))

    def _refusal(self, message: Message) -> str | None:
        if message.job != self.job:
            return f"foreign: for job {message.job!r}, this inbox is {self.job!r}"
        solve = SolveId.of(message)
        if self.solve is not None and solve < self.solve:
            return f"late: from {solve}, the current solve is {self.solve}"
        if self.solve is None or solve > self.solve:
            if message.iteration > 1:
                return f"too far ahead: iteration {message.iteration} of a solve not begun"
        elif 0 < message.iteration < self.floor:
            return f"late: iteration {message.iteration} is done (now at {self.floor})"
        elif message.iteration > self.floor + self.lookahead:
            return (
                f"too far ahead: iteration {message.iteration}, now at {self.floor} "
                f"(at most {self.lookahead} ahead)"
            )
        if (solve, message.kind, message.region, message.iteration) in self._held:
            return "duplicate"
        return self.check(message)
