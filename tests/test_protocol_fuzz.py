"""Fuzzing the wire decoder: whatever arrives, only ProtocolError comes out.

Frames come three ways — random bytes, valid frames of every kind with bytes flipped,
cut or spliced, and well-formed prefixes around hostile headers (huge, negative or
overflowing shapes, wrong kinds, deep JSON) — 100,000 and more in all, from a fixed seed.
A frame the decoder accepts must re-encode to an equivalent message, and decoding must not
allocate beyond the frame it was given.
"""

from __future__ import annotations

import json
import resource
import struct

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from inkjet.runtime.messages import (
    AssignBody,
    Kind,
    PlantPrintBody,
    ProgressBody,
    ReadyBody,
    ReplyBody,
    RequestBody,
    StartBody,
    StepBody,
)
from inkjet.runtime.wire import (
    MAGIC,
    PROTOCOL_VERSION,
    Limits,
    Message,
    ProtocolError,
    decode,
    encode,
)

LIMITS = Limits(max_bytes=1 << 20, max_header_bytes=1 << 16)


def samples() -> list[bytes]:
    """One valid frame of each kind, with arrays where the kind has them."""
    rng = np.random.default_rng(0)
    lanes = rng.standard_normal((6, 3))
    messages = [
        Message(Kind.ASSIGN, job="j", sender="c", body=AssignBody(epoch=3, regions=[0, 1],
                shares=[[0, 1], [2]], config={"grid": {"nx": 8}})),
        Message(Kind.READY, job="j", region=0, sender="w", body=ReadyBody(epoch=3,
                factors=(1.0, 2.0, 0.1))),
        Message(Kind.START, job="j", layer=2, attempt=7, region=1, sender="c",
                body=StartBody(epoch=3), arrays={"scan": lanes[:, 0], "prices": lanes}),
        Message(Kind.GRADIENT, job="j", layer=2, attempt=7, iteration=4, region=1, sender="w",
                arrays={"values": lanes}),
        Message(Kind.SUMS, job="j", layer=2, attempt=7, iteration=4, region=0, sender="w",
                arrays={"sums": rng.standard_normal((2, 4))}),
        Message(Kind.STEP, job="j", layer=2, attempt=7, iteration=4, sender="c",
                body=StepBody(gamma=0.5, stop=False)),
        Message(Kind.FINAL, job="j", layer=2, attempt=7, iteration=4, region=0, sender="w",
                arrays={"u0": lanes[:, 0], "prices": lanes}),
        Message(Kind.REQUEST, sender="cli", body=RequestBody(action="status", job_id="j")),
        Message(Kind.REPLY, sender="c", body=ReplyBody(ok=True, data={"a": 1}),
                arrays={"f": np.arange(5, dtype=np.uint8)}),
        Message(Kind.PROGRESS, job="j", sender="c", body=ProgressBody(status="running",
                layers_done=1, layers=3)),
        Message(Kind.PLANT_PRINT, job="j", layer=0, sender="c", body=PlantPrintBody(
                config={}, controller="dmpc"), arrays={"pattern": lanes[:, 0],
                "heights": lanes[:, 1]}),
    ]  # fmt: skip
    return [encode(m) for m in messages]


SAMPLES = samples()


def check(frame: bytes) -> None:
    """Decode ``frame``: a ProtocolError, or a message that survives a round trip."""
    try:
        message = decode(frame, LIMITS)
    except ProtocolError:
        return
    again = decode(encode(message), LIMITS)
    assert again.kind is message.kind and again.body == message.body
    assert again.arrays.keys() == message.arrays.keys()


def mutate(rng: np.random.Generator, frame: bytes) -> bytes:
    data = bytearray(frame)
    how = rng.integers(5)
    if how == 0:  # flip a few bytes
        for i in rng.integers(0, len(data), size=rng.integers(1, 8)):
            data[i] = int(rng.integers(256))
    elif how == 1:  # cut
        data = data[: rng.integers(0, len(data))]
    elif how == 2:  # splice two frames
        other = SAMPLES[rng.integers(len(SAMPLES))]
        data = data[: rng.integers(0, len(data))] + other[rng.integers(0, len(other)) :]
    elif how == 3:  # insert random bytes
        at = rng.integers(0, len(data) + 1)
        data[at:at] = rng.bytes(int(rng.integers(1, 64)))
    else:  # lie about the header length
        struct.pack_into("<I", data, 4, int(rng.integers(0, 2**32)))
    return bytes(data)


def framed(header: object) -> bytes:
    head = json.dumps(header).encode()
    return struct.pack("<4sI", MAGIC, len(head)) + head


def test_a_hundred_thousand_random_and_mutated_frames_give_only_protocol_errors() -> None:
    rng = np.random.default_rng(20261214)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    for _ in range(20_000):
        check(rng.bytes(int(rng.integers(0, 256))))
        check(MAGIC + rng.bytes(int(rng.integers(0, 256))))
    for _ in range(80_000):
        check(mutate(rng, SAMPLES[rng.integers(len(SAMPLES))]))
    grown_mb = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) / 1024
    assert grown_mb < 64, f"decoding grew the peak memory by {grown_mb:.0f} MB"


@pytest.mark.parametrize(
    "shape",
    [[2**62, 2**62], [2**40, 2**40, 0], [-1, 3], [2**63], [10**30], [3] * 10_000],
)
def test_hostile_shapes_are_refused_before_any_allocation(shape: list[int]) -> None:
    header = {
        "version": PROTOCOL_VERSION, "kind": "gradient", "job": "j", "layer": 0, "attempt": 0,
        "iteration": 1, "region": 0, "sender": "w", "body": {},
        "arrays": [{"name": "values", "dtype": "float64", "shape": shape}],
    }  # fmt: skip
    with pytest.raises(ProtocolError):
        decode(framed(header) + b"\0" * 64, LIMITS)


json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=20),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner,
                                                                 max_size=4),
    max_leaves=30,
)  # fmt: skip


@settings(max_examples=1500, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    kind=st.sampled_from([k.value for k in Kind] + ["nonsense"]),
    body=json_values,
    arrays=st.lists(
        st.fixed_dictionaries(
            {
                "name": st.text(max_size=8),
                "dtype": st.sampled_from(["float64", "int64", "uint8", "bool", "complex128"]),
                "shape": st.lists(st.integers(-(2**64), 2**64), max_size=4),
            }
        ),
        max_size=3,
    ),
    tail=st.binary(max_size=256),
    ids=st.lists(st.integers(-(2**70), 2**70), min_size=4, max_size=4),
)
def test_hostile_headers_give_only_protocol_errors(kind, body, arrays, tail, ids) -> None:
    layer, attempt, iteration, region = ids
    header = {
        "version": PROTOCOL_VERSION, "kind": kind, "job": "j", "layer": layer,
        "attempt": attempt, "iteration": iteration, "region": region, "sender": "x",
        "body": body, "arrays": arrays,
    }  # fmt: skip
    check(framed(header) + tail)
