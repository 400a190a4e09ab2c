"""The frame every runtime message travels as, and its encoder and decoder.

A message is one frame::

    b"INKJ" | u32 little-endian header length | header (JSON) | array bytes

The header's schema is a versioned pydantic model (:class:`Header`): the message's ids
(:class:`MessageIds`), a kind-specific body and the dtype and shape of each array. The arrays
follow as raw little-endian bytes in header order — never pickle, so decoding a hostile frame
can only fail, not run code. :func:`decode` checks sizes before allocating and raises
:class:`ProtocolError` for anything malformed; receivers log and drop those. What each kind
carries is :data:`inkjet.runtime.messages.SPECS`.

A :class:`Message` itself is a plain dataclass: a solve sends several per worker and iteration,
and building pydantic models for them cost more than the schema's checks, which both
:func:`encode` and :func:`decode` run once on the header as a dictionary (pydantic-core).
"""

from __future__ import annotations

import math
import struct
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from inkjet.runtime.messages import SPECS, Body, Empty, Kind

PROTOCOL_VERSION = 4
MAGIC = b"INKJ"
_PREFIX = struct.Struct("<4sI")

DTYPES: dict[str, np.dtype] = {
    "float64": np.dtype("<f8"),
    "int64": np.dtype("<i8"),
    "int32": np.dtype("<i4"),
    "uint8": np.dtype("u1"),
    "bool": np.dtype("?"),
}


class ProtocolError(ValueError):
    """A frame or key that is not a valid message of this protocol version."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class MessageIds(_Strict):
    """What a message is and whom it concerns: declared once, for the header and messages."""

    kind: Kind = Field(description="one of the kinds below")
    job: str = Field(
        "", max_length=64, description='job id (`[A-Za-z0-9][A-Za-z0-9_.-]{0,63}`), `""` if none'
    )
    layer: int = Field(-1, ge=-1, description="layer index, `-1` when not about a layer")
    attempt: int = Field(
        0, ge=0, description="solve attempt within the layer (a restart takes a new one)"
    )
    iteration: int = Field(
        0, ge=0, description="DMPC iteration s (1, 2, …), `0` when not per iteration"
    )
    region: int = Field(-1, ge=-1, description="region index, `-1` when not per region")
    sender: str = Field(
        "", max_length=64, description="worker id, `coordinator`, `plant-sim` or `cli`"
    )


ID_FIELDS: tuple[str, ...] = tuple(name for name in MessageIds.model_fields if name != "kind")


class ArrayLayout(_Strict):
    """Where one array is in the frame: its name, dtype and shape."""

    name: str = Field(min_length=1, max_length=200)
    dtype: Literal["float64", "int64", "int32", "uint8", "bool"]
    shape: tuple[int, ...] = Field(max_length=4)


class _Versioned(_Strict):
    version: int = Field(
        description=f"protocol version, now `{PROTOCOL_VERSION}`; any other is rejected"
    )


class Header(MessageIds, _Versioned):
    """The frame's JSON header; bases in this order keep ``version`` its first field."""

    body: dict[str, Any] = Field(
        default_factory=dict,
        description="kind-specific fields (tables below), validated by that kind's model",
    )
    arrays: list[ArrayLayout] = Field(
        default_factory=list,
        max_length=10_000,
        description="`[{name, dtype, shape}]` in the order the bytes follow, dtype one of "
        + " ".join(f"`{name}`" for name in DTYPES),
    )


@dataclass(frozen=True, slots=True)
class Message:
    """A decoded (or to-be-encoded) message: the ids of :class:`MessageIds` (same names and
    defaults), a body of its kind and named arrays. Checked where it crosses the wire."""

    kind: Kind
    job: str = ""
    layer: int = -1
    attempt: int = 0
    iteration: int = 0
    region: int = -1
    sender: str = ""
    body: Body = field(default_factory=Empty)
    arrays: dict[str, np.ndarray] = field(default_factory=dict)

    def ids(self) -> dict[str, Any]:
        """The header's id fields, by name."""
        return {name: getattr(self, name) for name in ID_FIELDS}

    def describe(self) -> str:
        """Short ids for log lines."""
        return f"{self.kind} " + " ".join(f"{name}={value!r}" for name, value in self.ids().items())


@dataclass(frozen=True)
class Limits:
    """Largest frame and header a receiver accepts; anything larger is dropped unread."""

    max_bytes: int = 256 * 2**20
    max_header_bytes: int = 4 * 2**20


DEFAULT_LIMITS = Limits()


def check_array_names(kind: Kind, names: Iterable[str]) -> None:
    """A kind carries exactly its array names (in any order), each once."""
    names = list(names)
    expected = SPECS[kind].arrays
    if len(set(names)) != len(names):
        raise ProtocolError(f"{kind}: duplicate array names")
    if expected is not None and set(names) != set(expected):
        raise ProtocolError(
            f"{kind} carries arrays {sorted(names)}, expected {sorted(map(str, expected))}"
        )


_DTYPE_NAMES = {dtype: name for name, dtype in DTYPES.items()}


def encode(message: Message) -> bytes:
    """The frame of ``message``; arrays are converted to little-endian C order.

    Raises :class:`ProtocolError` for a body of another kind, arrays not the kind's, or ids
    outside the header's schema — a message this side could not decode is never sent."""
    body_model = SPECS[message.kind].body
    if not isinstance(message.body, body_model):
        raise ProtocolError(f"{message.kind} needs a {body_model.__name__} body")
    check_array_names(message.kind, message.arrays)
    layouts, chunks = [], []
    for name, value in message.arrays.items():
        array = np.asarray(value)
        dtype_name = _DTYPE_NAMES.get(array.dtype.newbyteorder("<"))
        if dtype_name is None:
            raise ProtocolError(
                f"array {name!r}: dtype {array.dtype} is not one of {sorted(DTYPES)}"
            )
        chunks.append(np.ascontiguousarray(array, dtype=DTYPES[dtype_name]).data)
        layouts.append({"name": name, "dtype": dtype_name, "shape": array.shape})
    fields = {
        "version": PROTOCOL_VERSION,
        "kind": message.kind,
        **message.ids(),
        "body": message.body.model_dump(mode="json"),
        "arrays": layouts,
    }
    try:
        head = Header.model_validate(fields).model_dump_json().encode()
    except ValidationError as err:
        raise ProtocolError(f"cannot send {message.describe()}: {_first_error(err)}") from None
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
        body = SPECS[header.kind].body.model_validate(header.body)
    except ValidationError as err:
        raise ProtocolError(f"invalid {header.kind} body: {_first_error(err)}") from None
    check_array_names(header.kind, (layout.name for layout in header.arrays))
    arrays = _read_arrays(header.arrays, view[_PREFIX.size + head_len :])
    ids = {name: getattr(header, name) for name in ID_FIELDS}
    return Message(header.kind, **ids, body=body, arrays=arrays)


def _read_arrays(layouts: list[ArrayLayout], data: memoryview) -> dict[str, np.ndarray]:
    """The arrays ``layouts`` declare, once their sizes add up to exactly ``data``."""
    sizes = []
    for layout in layouts:
        if any(d < 0 for d in layout.shape):
            raise ProtocolError(f"array {layout.name!r} has a negative dimension {layout.shape}")
        size = math.prod(layout.shape) * DTYPES[layout.dtype].itemsize  # exact: Python ints
        if size > len(data):
            raise ProtocolError(
                f"array {layout.name!r} of shape {layout.shape} needs {size} bytes, the frame "
                f"carries {len(data)}"
            )
        sizes.append(size)
    if sum(sizes) != len(data):
        raise ProtocolError(f"arrays declare {sum(sizes)} bytes, the frame carries {len(data)}")
    arrays, offset = {}, 0
    for layout, size in zip(layouts, sizes, strict=True):
        chunk = data[offset : offset + size]
        arrays[layout.name] = (
            np.frombuffer(chunk, dtype=DTYPES[layout.dtype]).reshape(layout.shape).copy()
        )
        offset += size
    return arrays


def _first_error(err: ValidationError) -> str:
    item = err.errors()[0]
    where = ".".join(str(p) for p in item["loc"])
    return f"{where}: {item['msg']}" if where else item["msg"]
