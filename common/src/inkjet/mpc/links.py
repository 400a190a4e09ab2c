"""Algorithm 1's link calls as messages: one mapping for workers, coordinator and one process.

:class:`MessageShareLink` (a :class:`~inkjet.mpc.algorithm.ShareLink`) and
:class:`MessagePriceLink` (a :class:`~inkjet.mpc.algorithm.PriceLink`) turn every call into
a :class:`~inkjet.runtime.wire.Message` of the solve, with its arrays in the order the
protocol lists them, and read arrived messages back. Where messages go and where arrived
ones wait is a transport's business, as in an HTTP client with real and in-memory
transports:

* on a cluster, an :class:`Outbox` that publishes on Zenoh and the service's
  :class:`~inkjet.runtime.inbox.Inbox`, which drops what must not be used;
* in one process, :class:`MemoryTransport`, a dictionary of messages by slot — optionally
  through the wire format (``wire=True``), so frames are encoded and decoded without a router.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from inkjet.mpc.price_step import Step
from inkjet.runtime.inbox import SolveId
from inkjet.runtime.messages import SPECS, Body, Empty, Kind, StartBody, StepBody
from inkjet.runtime.wire import Message, decode, encode


def array_names(kind: Kind) -> tuple[str, ...]:
    """The arrays a solve message of ``kind`` carries, in the protocol's order."""
    names = SPECS[kind].arrays
    if names is None:
        raise ValueError(f"{kind} is not a message of a solve")
    return names


Post = Callable[[Message], None]
"""Sends one message on its way (publishes it, or holds it in memory)."""


class Mailbox(Protocol):
    """Where arrived messages of the current solve wait, by slot."""

    def get(self, kind: Kind, region: int, iteration: int) -> Message | None: ...

    def advance(self, floor: int) -> None:
        """Iterations below ``floor`` are done: their messages may go."""
        ...


@dataclass(frozen=True)
class Outbox:
    """The ids every message of one solve carries, and where they go."""

    post: Post
    job: str
    solve: SolveId
    sender: str

    def send(
        self,
        kind: Kind,
        region: int,
        iteration: int,
        *arrays: np.ndarray,
        body: Body | None = None,
    ) -> None:
        self.post(
            Message(
                kind,
                job=self.job,
                layer=self.solve.layer,
                attempt=self.solve.attempt,
                iteration=iteration,
                region=region,
                sender=self.sender,
                body=Empty() if body is None else body,
                arrays=dict(zip(array_names(kind), arrays, strict=True)),
            )
        )


def unpack(message: Message) -> tuple[np.ndarray, ...]:
    """The message's arrays in the protocol's order for its kind."""
    return tuple(message.arrays[name] for name in array_names(message.kind))


def shape_error(message: Message, *shapes: tuple[int, ...]) -> str | None:
    """Why the message's arrays are not float64 of ``shapes`` (protocol order), or None."""
    for name, shape in zip(array_names(message.kind), shapes, strict=True):
        array = message.arrays[name]
        if array.shape != shape or array.dtype != np.float64:
            return f"{name} of shape {array.shape} {array.dtype}, expected {shape} float64"
    return None


class MessageShareLink:
    """A share's link calls as messages: starts, halo gradients and steps in; exports, sums out."""

    def __init__(self, outbox: Outbox, mailbox: Mailbox) -> None:
        self.outbox, self.mailbox = outbox, mailbox

    def start(self, region: int) -> tuple[np.ndarray, np.ndarray] | None:
        message = self.mailbox.get(Kind.START, region, 0)
        return None if message is None else unpack(message)  # type: ignore[return-value]

    def gradient(self, region: int, iteration: int) -> np.ndarray | None:
        message = self.mailbox.get(Kind.GRADIENT, region, iteration)
        return None if message is None else unpack(message)[0]

    def step(self, iteration: int) -> tuple[Step, bool] | None:
        message = self.mailbox.get(Kind.STEP, -1, iteration)
        if message is None:
            return None
        body = message.body
        assert isinstance(body, StepBody)  # the protocol's table fixes each kind's body
        return Step(body.gamma, body.momentum, body.retry), body.stop

    def send_gradient(self, region: int, iteration: int, values: np.ndarray) -> None:
        self.outbox.send(Kind.GRADIENT, region, iteration, values)

    def send_sums(self, lead: int, iteration: int, sums: np.ndarray) -> None:
        self.outbox.send(Kind.SUMS, lead, iteration, sums)

    def send_final(self, lead: int, iteration: int, u0: np.ndarray, prices: np.ndarray) -> None:
        self.outbox.send(Kind.FINAL, lead, iteration, u0, prices)


class MessagePriceLink:
    """The coordinator's link calls as messages: starts and steps out; sums and finals in.

    ``epoch`` is the assignment the starts are for; workers drop starts of another.
    """

    def __init__(self, outbox: Outbox, mailbox: Mailbox, epoch: int = 0) -> None:
        self.outbox, self.mailbox, self.epoch = outbox, mailbox, epoch

    def send_start(self, region: int, scan: np.ndarray, prices: np.ndarray) -> None:
        self.outbox.send(Kind.START, region, 0, scan, prices, body=StartBody(epoch=self.epoch))

    def sums(self, lead: int, iteration: int) -> np.ndarray | None:
        message = self.mailbox.get(Kind.SUMS, lead, iteration)
        return None if message is None else unpack(message)[0]

    def send_step(self, iteration: int, step: Step, stop: bool) -> None:
        body = StepBody(gamma=step.gamma, stop=stop, momentum=step.momentum, retry=step.retry)
        self.outbox.send(Kind.STEP, -1, iteration, body=body)
        # every share has read the values before this iteration's, or it sent no sums
        self.mailbox.advance(iteration)

    def final(self, lead: int, iteration: int) -> tuple[np.ndarray, np.ndarray] | None:
        message = self.mailbox.get(Kind.FINAL, lead, iteration)
        return None if message is None else unpack(message)  # type: ignore[return-value]


class MemoryTransport:
    """Post and mailbox in one process: messages held by slot, arrays by reference.

    ``wire``: every message is encoded to its frame and decoded again on the way, so a
    solve in one process runs through the wire format (at the cost of the copies).
    """

    def __init__(self, wire: bool = False) -> None:
        self.wire = wire
        self._held: dict[tuple[Kind, int, int], Message] = {}

    def post(self, message: Message) -> None:
        if self.wire:
            message = decode(encode(message))
        self._held[(message.kind, message.region, message.iteration)] = message

    def get(self, kind: Kind, region: int, iteration: int) -> Message | None:
        return self._held.get((kind, region, iteration))

    def advance(self, floor: int) -> None:
        self._held = {slot: m for slot, m in self._held.items() if slot[2] >= floor}

    def links(self) -> tuple[MessageShareLink, MessagePriceLink]:
        """A share link and a price link that talk through this transport."""
        outbox = Outbox(self.post, "", SolveId(0, 0), "")
        return MessageShareLink(outbox, self), MessagePriceLink(outbox, self)
