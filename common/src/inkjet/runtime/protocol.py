"""Key expressions and the wire format of every runtime message.

A message is one frame::

    b"INKJ" | u32 little-endian header length | header (JSON) | array bytes

The header is a versioned pydantic model: who sent it, for which job, layer, solve attempt,
iteration and region, a kind-specific body, and the dtype and shape of each array. The
arrays follow as raw little-endian bytes in header order — never pickle, so decoding a
hostile frame can only fail, not run code. :func:`decode` checks sizes before allocating
and raises :class:`ProtocolError` for anything malformed; receivers log and drop those.
"""

from __future__ import annotations

import math
import re
import struct
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

PROTOCOL_VERSION = 2
MAGIC = b"INKJ"
_PREFIX = struct.Struct("<4sI")
NAME_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$"
_NAME = re.compile(NAME_PATTERN)
_NAMESPACE = re.compile(r"^[A-Za-z0-9_-]+(/[A-Za-z0-9_-]+)*$")


class ProtocolError(ValueError):
    """A frame or key that is not a valid message of this protocol version."""


class Kind(StrEnum):
    """What a message is; each kind has one body model and a fixed set of arrays."""

    ASSIGN = "assign"  # coordinator → worker: the regions of a job it holds now (its share)
    READY = "ready"  # worker → coordinator: a share is built (Lipschitz factors)
    START = "start"  # coordinator → region: its scan and warm-start λ_j of a solve attempt
    PRICE = "price"  # region → neighbours: λ_j^s on the nodes other shares' bands hold
    PRIMAL = "primal"  # region → neighbours: e_j^s and u_j^s on those nodes
    SUMS = "sums"  # share → coordinator: PartialSums of its regions at iteration s
    STEP = "step"  # coordinator → shares: γ^s and whether to stop
    FINAL = "final"  # share → coordinator: u_0 on its nodes and the final λ
    REQUEST = "request"  # client → coordinator API
    REPLY = "reply"  # coordinator/plant → client, answer to a query
    PROGRESS = "progress"  # coordinator → anyone: a job's state changed
    PLANT_PRINT = "plant_print"  # coordinator → plant: print one layer


DTYPES: dict[str, np.dtype] = {
    "float64": np.dtype("<f8"),
    "int64": np.dtype("<i8"),
    "int32": np.dtype("<i4"),
    "uint8": np.dtype("u1"),
    "bool": np.dtype("?"),
}


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Empty(_Model):
    """Body of kinds whose content is all in ids and arrays."""


class AssignBody(_Model):
    epoch: int = Field(ge=0, description="bumped by every reassignment of the job")
    regions: list[int] = Field(description="regions this worker holds; empty releases the job")
    shares: list[list[int]] = Field(
        default_factory=list,
        max_length=100_000,
        description="the regions of every worker's share, to derive the exchange plan",
    )
    config: dict[str, Any] = Field(description="the JobConfig, model_dump(mode='json')")


class ReadyBody(_Model):
    epoch: int = Field(ge=0)
    factors: tuple[float, float, float] = Field(description="Share.lipschitz_factors()")
    error: str = Field("", description="why the worker cannot build its share, if it cannot")


class StartBody(_Model):
    epoch: int = Field(ge=0)


class StepBody(_Model):
    gamma: float
    stop: bool


Action = Literal["submit", "jobs", "status", "result", "cancel", "workers"]


class RequestBody(_Model):
    action: Action
    job_id: str | None = Field(None, pattern=NAME_PATTERN)
    config: dict[str, Any] | None = None


class ReplyBody(_Model):
    ok: bool
    reason: str = ""
    data: dict[str, Any] = Field(default_factory=dict)


ADMIN = "admin"
"""The user who may see, cancel and fetch every job; others only their own."""
DEFAULT_USER = "client"
"""The user of the default client certificate, and of every client on an insecure cluster."""

JobStatus = Literal["queued", "running", "done", "failed", "cancelled"]
TERMINAL: frozenset[str] = frozenset({"done", "failed", "cancelled"})
EXIT_CODES = {"done": 0, "failed": 1, "cancelled": 3}
"""Exit code of ``inkjet submit`` per final job status."""


class ProgressBody(_Model):
    status: JobStatus
    layers_done: int = Field(ge=0)
    layers: int = Field(ge=0)
    iterations: int = Field(0, ge=0)
    seconds: float = 0.0
    message: str = ""


class PlantPrintBody(_Model):
    config: dict[str, Any]
    controller: str = Field(pattern=NAME_PATTERN)


BODIES: dict[Kind, type[_Model]] = {
    Kind.ASSIGN: AssignBody,
    Kind.READY: ReadyBody,
    Kind.START: StartBody,
    Kind.PRICE: Empty,
    Kind.PRIMAL: Empty,
    Kind.SUMS: Empty,
    Kind.STEP: StepBody,
    Kind.FINAL: Empty,
    Kind.REQUEST: RequestBody,
    Kind.REPLY: ReplyBody,
    Kind.PROGRESS: ProgressBody,
    Kind.PLANT_PRINT: PlantPrintBody,
}

ARRAYS: dict[Kind, tuple[str, ...] | None] = {
    Kind.ASSIGN: (),
    Kind.READY: (),
    Kind.START: ("scan", "prices"),
    Kind.PRICE: ("values",),
    Kind.PRIMAL: ("values",),
    Kind.SUMS: ("sums",),
    Kind.STEP: (),
    Kind.FINAL: ("u0", "prices"),
    Kind.REQUEST: (),
    Kind.REPLY: None,
    Kind.PROGRESS: (),
    Kind.PLANT_PRINT: ("pattern", "heights"),
}
"""Array names each kind carries exactly, in order; None: any names (replies carry files …)."""


def array_names(kind: Kind) -> tuple[str, ...]:
    """The arrays ``kind`` carries, in the order links pack and unpack them."""
    names = ARRAYS[kind]
    if names is None:
        raise ProtocolError(f"{kind} carries arrays of any name")
    return names


class ArraySpec(_Model):
    name: str = Field(min_length=1, max_length=200)
    dtype: Literal["float64", "int64", "int32", "uint8", "bool"]
    shape: tuple[int, ...] = Field(max_length=4)


class Header(_Model):
    version: int
    kind: Kind
    job: str = Field("", max_length=64)
    layer: int = Field(-1, ge=-1)
    attempt: int = Field(0, ge=0)
    iteration: int = Field(0, ge=0)
    region: int = Field(-1, ge=-1)
    sender: str = Field("", max_length=64)
    body: dict[str, Any] = Field(default_factory=dict)
    arrays: list[ArraySpec] = Field(default_factory=list, max_length=10_000)


@dataclass(frozen=True)
class Limits:
    """Largest frame and header a receiver accepts; anything larger is dropped unread."""

    max_bytes: int = 256 * 2**20
    max_header_bytes: int = 4 * 2**20


DEFAULT_LIMITS = Limits()


@dataclass(frozen=True)
class Message:
    """A decoded (or to-be-encoded) message: ids, a validated body and named arrays."""

    kind: Kind
    job: str = ""
    layer: int = -1
    attempt: int = 0
    iteration: int = 0
    region: int = -1
    sender: str = ""
    body: _Model = field(default_factory=Empty)
    arrays: dict[str, np.ndarray] = field(default_factory=dict)

    def describe(self) -> str:
        """Short ids for log lines."""
        return (
            f"{self.kind} job={self.job or '-'} layer={self.layer} attempt={self.attempt} "
            f"iteration={self.iteration} region={self.region} from {self.sender or '?'}"
        )


def encode(message: Message) -> bytes:
    """The frame of ``message``; arrays are converted to little-endian C order."""
    if not isinstance(message.body, BODIES[message.kind]):
        raise ProtocolError(f"{message.kind} needs a {BODIES[message.kind].__name__} body")
    specs, chunks = [], []
    for name, value in message.arrays.items():
        array = np.asarray(value)
        little = array.dtype.newbyteorder("<")
        dtype_name = next((k for k, d in DTYPES.items() if d == little), None)
        if dtype_name is None:
            raise ProtocolError(
                f"array {name!r}: dtype {array.dtype} is not one of {sorted(DTYPES)}"
            )
        chunks.append(np.ascontiguousarray(array, dtype=DTYPES[dtype_name]).tobytes())
        specs.append(ArraySpec(name=name, dtype=dtype_name, shape=array.shape))  # type: ignore[arg-type]
    header = Header(
        version=PROTOCOL_VERSION,
        kind=message.kind,
        job=message.job,
        layer=message.layer,
        attempt=message.attempt,
        iteration=message.iteration,
        region=message.region,
        sender=message.sender,
        body=message.body.model_dump(mode="json"),
        arrays=specs,
    )
    head = header.model_dump_json().encode()
    return b"".join([_PREFIX.pack(MAGIC, len(head)), head, *chunks])


def decode(frame: bytes | bytearray | memoryview, limits: Limits = DEFAULT_LIMITS) -> Message:
    """Validate and decode one frame, or raise :class:`ProtocolError` saying what is wrong."""
    view = memoryview(frame)
    if len(view) > limits.max_bytes:
        raise ProtocolError(f"frame of {len(view)} bytes exceeds the limit of {limits.max_bytes}")
    if len(view) < _PREFIX.size:
        raise ProtocolError(f"frame of {len(view)} bytes is shorter than the prefix")
    magic, head_len = _PREFIX.unpack_from(view)
    if magic != MAGIC:
        raise ProtocolError(f"bad magic {bytes(magic)!r}: not an inkjet message")
    if head_len > limits.max_header_bytes or _PREFIX.size + head_len > len(view):
        raise ProtocolError(f"header length {head_len} is over the limit or past the frame end")
    try:
        header = Header.model_validate_json(bytes(view[_PREFIX.size : _PREFIX.size + head_len]))
    except ValidationError as err:
        raise ProtocolError(f"invalid header: {_first_error(err)}") from None
    if header.version != PROTOCOL_VERSION:
        raise ProtocolError(
            f"protocol version {header.version}, this side speaks {PROTOCOL_VERSION}"
        )
    try:
        body = BODIES[header.kind].model_validate(header.body)
    except ValidationError as err:
        raise ProtocolError(f"invalid {header.kind} body: {_first_error(err)}") from None
    arrays = _read_arrays(header, view[_PREFIX.size + head_len :])
    return Message(
        kind=header.kind,
        job=header.job,
        layer=header.layer,
        attempt=header.attempt,
        iteration=header.iteration,
        region=header.region,
        sender=header.sender,
        body=body,
        arrays=arrays,
    )


def _read_arrays(header: Header, data: memoryview) -> dict[str, np.ndarray]:
    names = [spec.name for spec in header.arrays]
    expected = ARRAYS[header.kind]
    if len(set(names)) != len(names):
        raise ProtocolError(f"{header.kind}: duplicate array names")
    if expected is not None and set(names) != set(expected):
        raise ProtocolError(
            f"{header.kind} carries arrays {sorted(names)}, expected {sorted(expected)}"
        )
    sizes = []
    for spec in header.arrays:
        if any(d < 0 for d in spec.shape):
            raise ProtocolError(f"array {spec.name!r} has a negative dimension {spec.shape}")
        size = math.prod(spec.shape) * DTYPES[spec.dtype].itemsize  # exact: Python ints
        if size > len(data):
            raise ProtocolError(
                f"array {spec.name!r} of shape {spec.shape} needs {size} bytes, the frame "
                f"carries {len(data)}"
            )
        sizes.append(size)
    if sum(sizes) != len(data):
        raise ProtocolError(f"arrays declare {sum(sizes)} bytes, the frame carries {len(data)}")
    arrays, offset = {}, 0
    for spec, size in zip(header.arrays, sizes, strict=True):
        chunk = data[offset : offset + size]
        arrays[spec.name] = (
            np.frombuffer(chunk, dtype=DTYPES[spec.dtype]).reshape(spec.shape).copy()
        )
        offset += size
    return arrays


def _first_error(err: ValidationError) -> str:
    item = err.errors()[0]
    where = ".".join(str(p) for p in item["loc"])
    return f"{where}: {item['msg']}" if where else item["msg"]


@dataclass(frozen=True)
class KeyInfo:
    """What a job key expression says about its message, to cross-check with the header."""

    kind: Kind
    job: str
    layer: int = -1
    region: int = -1


class Keys:
    """Every key expression of one namespace (see docs/protocol.md)."""

    def __init__(self, namespace: str = "inkjet") -> None:
        if not _NAMESPACE.match(namespace):
            raise ValueError(
                f"namespace {namespace!r} must be '/'-separated chunks of "
                "letters, digits, '_' and '-'"
            )
        self.ns = namespace

    def coordinator_api(self, user: str, action: str) -> str:
        """A client's API key: its user name (its certificate's common name), then the action.

        The router admits a user's certificate under its own name only, so the name in the
        key is authenticated; the coordinator reads ownership from it.
        """
        return f"{self.ns}/coordinator/api/{user}/{action}"

    def user_of(self, key: str) -> str:
        """The user of an API key (see :meth:`coordinator_api`)."""
        prefix = f"{self.ns}/coordinator/api/"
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
        return f"{self.ns}/plant/print"

    def assign(self, worker: str) -> str:
        return f"{self.ns}/assign/{worker}"

    def ready(self, job: str, region: int | str = "*") -> str:
        return f"{self.ns}/job/{job}/ready/{region}"

    def layer_key(
        self, kind: Kind, job: str, layer: int | str = "*", region: int | str = "*"
    ) -> str:
        """Per-layer keys: start, price, primal, sums and final carry a region, step none."""
        if kind is Kind.STEP:
            return f"{self.ns}/job/{job}/layer/{layer}/step"
        return f"{self.ns}/job/{job}/layer/{layer}/{kind}/{region}"

    def of(self, message: Message) -> str:
        """The key a worker's or the coordinator's job message is published on."""
        if message.kind is Kind.READY:
            return self.ready(message.job, message.region)
        if message.kind is Kind.STEP or message.kind in LAYER_KINDS:
            return self.layer_key(message.kind, message.job, message.layer, message.region)
        raise ProtocolError(f"{message.kind} is not published on a job key")

    def progress(self, job: str = "*") -> str:
        return f"{self.ns}/job/{job}/progress"

    def parse(self, key: str) -> KeyInfo:
        """Kind, job, layer and region of a job key; :class:`ProtocolError` if not one."""
        prefix = f"{self.ns}/job/"
        if not key.startswith(prefix):
            raise ProtocolError(f"{key!r} is not under {prefix}")
        parts = key[len(prefix) :].split("/")
        try:
            if len(parts) == 2 and parts[1] == "progress":
                return KeyInfo(Kind.PROGRESS, parts[0])
            if len(parts) == 3 and parts[1] == "ready":
                return KeyInfo(Kind.READY, parts[0], -1, _index(parts[2]))
            if len(parts) == 4 and parts[1] == "layer" and parts[3] == "step":
                return KeyInfo(Kind.STEP, parts[0], _index(parts[2]))
            if len(parts) == 5 and parts[1] == "layer" and parts[3] in LAYER_KINDS:
                return KeyInfo(Kind(parts[3]), parts[0], _index(parts[2]), _index(parts[4]))
        except ValueError:
            pass
        raise ProtocolError(f"{key!r} is not a job key of this protocol")


LAYER_KINDS = frozenset({"start", "price", "primal", "sums", "final"})


def _index(text: str) -> int:
    if not text.isdigit() or len(text) > 9:
        raise ValueError(text)
    return int(text)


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
