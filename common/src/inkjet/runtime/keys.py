"""Key expressions: where each kind travels, and reading a job key back into its ids.

The shape of every message key is :attr:`inkjet.runtime.messages.KindSpec.key`; this module
puts the namespace in front, fills in the ids and parses them back, so a received message can
be checked against the key it came on (:func:`decode_job_sample`).
"""

from __future__ import annotations

import functools
import re
import string
from dataclasses import dataclass

from inkjet.runtime.messages import NAME_PATTERN, SPECS, Kind
from inkjet.runtime.wire import DEFAULT_LIMITS, Limits, Message, ProtocolError, decode

ADMIN = "admin"
"""The user who may see, cancel and fetch every job; others only their own."""
DEFAULT_USER = "client"
"""The user of the default client certificate, and of every client on an insecure cluster."""

_NAME = re.compile(NAME_PATTERN)
_NAMESPACE = re.compile(r"^[A-Za-z0-9_-]+(/[A-Za-z0-9_-]+)*$")


@dataclass(frozen=True)
class KeyInfo:
    """What a job key expression says about its message, to cross-check with the header."""

    kind: Kind
    job: str
    layer: int = -1
    region: int = -1


@functools.cache  # every message sent or received asks: a table lookup, not a parse
def key_shape(kind: Kind) -> str:
    """The key of ``kind`` below ``{ns}/``, placeholders but ``{kind}`` still open."""
    shape = SPECS[kind].key
    if shape is None:
        raise ValueError(f"{kind} travels as the answer to a query, on the query's key")
    return shape.replace("{kind}", kind.value)


@functools.cache
def placeholders(kind: Kind) -> tuple[str, ...]:
    """The ids ``kind``'s key names, e.g. ``("job", "layer", "region")``."""
    return tuple(f for _, f, _, _ in string.Formatter().parse(key_shape(kind)) if f)


JOB_KINDS: tuple[Kind, ...] = tuple(
    kind for kind, spec in SPECS.items() if spec.key is not None and "{job}" in spec.key
)
"""Kinds sent on job keys, whose headers must agree with the key."""


class Keys:
    """Every key expression of one namespace (see docs/protocol.md)."""

    def __init__(self, namespace: str = "inkjet") -> None:
        if not _NAMESPACE.match(namespace):
            raise ValueError(
                f"namespace {namespace!r} must be '/'-separated chunks of "
                "letters, digits, '_' and '-'"
            )
        self.ns = namespace

    def of(self, kind: Kind, **ids: int | str) -> str:
        """The key of ``kind`` with ``ids`` filled in; a missing id is the wildcard ``*``."""
        values = {name: ids.get(name, "*") for name in placeholders(kind)}
        return f"{self.ns}/" + key_shape(kind).format(**values)

    def of_message(self, message: Message) -> str:
        """The key ``message`` travels on: its kind's, with the ids of its header."""
        return self.of(message.kind, **message.ids())

    def coordinator_api(self, user: str, action: str) -> str:
        """A client's API key: its user name (its certificate's common name), then the action.

        The router admits a user's certificate under its own name only, so the name in the
        key is authenticated; the coordinator reads ownership from it.
        """
        return self.of(Kind.REQUEST, user=user, action=action)

    def user_of(self, key: str) -> str:
        """The user of an API key (see :meth:`coordinator_api`)."""
        prefix = f"{self.ns}/" + key_shape(Kind.REQUEST).partition("{user}")[0]
        user = key.removeprefix(prefix).partition("/")[0]
        if not key.startswith(prefix) or not _NAME.match(user):
            raise ProtocolError(f"{key!r} is not an API key")
        return user

    @property
    def coordinator_alive(self) -> str:
        return f"{self.ns}/coordinator/alive"

    def worker_alive(self, worker: str) -> str:
        return f"{self.ns}/workers/{worker}"

    @property
    def workers_alive(self) -> str:
        return f"{self.ns}/workers/*"

    def worker_of(self, key: str) -> str:
        """Worker id of a liveliness key."""
        prefix = f"{self.ns}/workers/"
        if not key.startswith(prefix) or not _NAME.match(key[len(prefix) :]):
            raise ProtocolError(f"{key!r} is not a worker liveliness key")
        return key[len(prefix) :]

    @property
    def plant_alive(self) -> str:
        return f"{self.ns}/plant/alive"

    @property
    def plant_print(self) -> str:
        return self.of(Kind.PLANT_PRINT)

    def assign(self, worker: str) -> str:
        return self.of(Kind.ASSIGN, worker=worker)

    def ready(self, job: str, region: int | str = "*") -> str:
        return self.of(Kind.READY, job=job, region=region)

    def layer_key(
        self, kind: Kind, job: str, layer: int | str = "*", region: int | str = "*"
    ) -> str:
        """Per-layer keys: start, price, primal, sums and final carry a region, step none."""
        if "layer" not in placeholders(kind):
            raise ValueError(f"{kind} has no per-layer key")
        return self.of(kind, job=job, layer=layer, region=region)

    def progress(self, job: str = "*") -> str:
        return self.of(Kind.PROGRESS, job=job)

    def parse(self, key: str) -> KeyInfo:
        """Kind, job, layer and region of a job key; :class:`ProtocolError` if not one."""
        prefix = f"{self.ns}/"
        parts = key.removeprefix(prefix).split("/") if key.startswith(prefix) else []
        for kind in JOB_KINDS:
            ids = _match(_segments(kind), parts)
            if ids is not None:
                return KeyInfo(kind, **ids)  # type: ignore[arg-type]
        raise ProtocolError(f"{key!r} is not a job key of this protocol")


@functools.cache
def _segments(kind: Kind) -> tuple[str, ...]:
    return tuple(key_shape(kind).split("/"))


def _match(shape: tuple[str, ...], parts: list[str]) -> dict[str, int | str] | None:
    """The ids of ``parts`` if they have ``shape``: literal segments equal, indices numbers."""
    if len(shape) != len(parts):
        return None
    ids: dict[str, int | str] = {}
    for segment, part in zip(shape, parts, strict=True):
        if segment == "{job}":
            ids["job"] = part
        elif segment in ("{layer}", "{region}"):
            if not part.isdigit() or len(part) > 9:
                return None
            ids[segment.strip("{}")] = int(part)
        elif segment != part:
            return None
    return ids


def decode_job_sample(
    keys: Keys, key: str, frame: bytes, limits: Limits = DEFAULT_LIMITS
) -> Message:
    """Decode a message received on a job key and check that key and header agree.

    A header that names another job, layer, region or kind than its key is foreign — a
    confused or malicious sender — and is rejected like a malformed frame.
    """
    info = keys.parse(key)
    message = decode(frame, limits)
    if (message.kind, message.job, message.layer, message.region) != (
        info.kind,
        info.job,
        info.layer,
        info.region,
    ):
        raise ProtocolError(f"header ({message.describe()}) does not match key {key!r}")
    return message
