"""Runtime wire format, key expressions, the inbox's drop rules, halo plan and assignment."""

from __future__ import annotations

import dataclasses
import json
import logging
import struct

import numpy as np
import pytest
from inkjet.model.grid import Grid
from inkjet.model.regions import partition
from inkjet.model.tiles import Halo
from inkjet.model.tiling import RegionGrid, Tiling
from inkjet.mpc.exchange import ExchangePlan
from inkjet.runtime.inbox import Inbox, SolveId
from inkjet.runtime.keys import Keys, decode_job_sample
from inkjet.runtime.messages import Empty, Kind, StartBody, StepBody
from inkjet.runtime.session import SessionSettings
from inkjet.runtime.wire import (
    MAGIC,
    PROTOCOL_VERSION,
    Limits,
    Message,
    MessageIds,
    ProtocolError,
    decode,
    encode,
)
from inkjet_coordinator.assign import balance, regions_of

KEYS = Keys("inkjet")


def price(
    iteration: int = 1,
    region: int = 0,
    values: np.ndarray | None = None,
    job: str = "j1",
    layer: int = 0,
    attempt: int = 1,
) -> Message:
    return Message(
        Kind.GRADIENT,
        job=job,
        layer=layer,
        attempt=attempt,
        iteration=iteration,
        region=region,
        sender="w0",
        arrays={"values": np.arange(3.0) if values is None else values},
    )


def test_round_trip_keeps_ids_body_and_exact_bits() -> None:
    awkward = np.array([0.1, 1 / 3, np.nextafter(1.0, 2.0), -0.0, 1e-308, np.pi * 1e300])
    step = Message(
        Kind.STEP,
        job="j1",
        layer=3,
        attempt=7,
        iteration=12,
        sender="coordinator",
        body=StepBody(gamma=float(awkward[1] * 1e-7), stop=True),
    )
    back = decode(encode(step))
    assert back.body == step.body and back.describe() == step.describe()
    start = Message(
        Kind.START,
        job="j1",
        layer=0,
        attempt=1,
        region=2,
        body=StartBody(epoch=5),
        arrays={"scan": awkward[::-1], "prices": awkward.reshape(2, 3)},
    )
    decoded = decode(encode(start))
    for name, array in start.arrays.items():
        np.testing.assert_array_equal(decoded.arrays[name], array)
        assert decoded.arrays[name].tobytes() == np.ascontiguousarray(array).tobytes()
        assert decoded.arrays[name].flags.writeable


def test_big_endian_arrays_travel_as_little_endian_values() -> None:
    values = np.arange(4.0).astype(">f8")
    assert decode(encode(price(values=values))).arrays["values"].tolist() == [0, 1, 2, 3]


def test_floats_in_bodies_round_trip_exactly() -> None:
    for gamma in (0.1, 1 / 3, 2.0**-1074, 1.7976931348623157e308, 123456.789e-12):
        body = decode(encode(Message(Kind.STEP, body=StepBody(gamma=gamma, stop=False)))).body
        assert body.gamma == gamma  # type: ignore[attr-defined]


def frame_with_header(header: dict, payload: bytes = b"") -> bytes:
    head = json.dumps(header).encode()
    return MAGIC + struct.pack("<I", len(head)) + head + payload


@pytest.mark.parametrize(
    ("frame", "complaint"),
    [
        (b"", "shorter than the prefix"),
        (b"XXXX" + bytes(8), "bad magic"),
        (MAGIC + struct.pack("<I", 10**6) + b"{}", "past the frame end"),
        (MAGIC + struct.pack("<I", 2) + b"{]", "invalid header"),
        (frame_with_header({"version": 99, "kind": "gradient"}), "protocol version 99"),
        (frame_with_header({"version": PROTOCOL_VERSION, "kind": "bogus"}), "invalid header"),
        (
            frame_with_header({"version": PROTOCOL_VERSION, "kind": "gradient", "extra": 1}),
            "invalid header",
        ),
        (
            frame_with_header(
                {"version": PROTOCOL_VERSION, "kind": "step", "body": {"gamma": "x", "stop": 1}}
            ),
            "invalid step body",
        ),
        (
            frame_with_header({"version": PROTOCOL_VERSION, "kind": "gradient", "arrays": []}),
            "expected ['values']",
        ),
        (
            frame_with_header(
                {
                    "version": PROTOCOL_VERSION,
                    "kind": "gradient",
                    "arrays": [{"name": "values", "dtype": "object", "shape": [1]}],
                }
            ),
            "invalid header",
        ),
        (
            frame_with_header(
                {
                    "version": PROTOCOL_VERSION,
                    "kind": "gradient",
                    "arrays": [{"name": "values", "dtype": "float64", "shape": [3]}],
                },
                bytes(16),
            ),
            "needs 24 bytes, the frame carries 16",
        ),
        (
            frame_with_header(
                {
                    "version": PROTOCOL_VERSION,
                    "kind": "gradient",
                    "arrays": [{"name": "values", "dtype": "float64", "shape": [-1]}],
                }
            ),
            "negative dimension",
        ),
        (
            frame_with_header(
                {
                    "version": PROTOCOL_VERSION,
                    "kind": "gradient",
                    "arrays": [{"name": "values", "dtype": "float64", "shape": [10**12, 10**12]}],
                }
            ),
            "needs 8000000000000000000000000 bytes",
        ),
    ],
)
def test_malformed_frames_are_rejected_with_a_reason(frame: bytes, complaint: str) -> None:
    with pytest.raises(ProtocolError, match=complaint.replace("[", r"\[").replace("]", r"\]")):
        decode(frame)


def test_oversized_frames_and_headers_are_rejected_unread() -> None:
    frame = encode(price(values=np.zeros(1000)))
    with pytest.raises(ProtocolError, match="exceeds the limit"):
        decode(frame, Limits(max_bytes=1000))
    with pytest.raises(ProtocolError, match="over the limit"):
        decode(frame, Limits(max_header_bytes=10))


def test_encode_refuses_unsupported_arrays_and_wrong_bodies() -> None:
    with pytest.raises(ProtocolError, match="dtype"):
        encode(price(values=np.array(["a"])))
    with pytest.raises(ProtocolError, match="StepBody"):
        encode(Message(Kind.STEP, body=Empty()))


def test_encode_refuses_ids_the_header_schema_does_not_allow() -> None:
    """A message the receiver would drop is refused where it is made, naming the field."""
    with pytest.raises(ProtocolError, match="layer"):
        encode(Message(Kind.STEP, layer=-2, body=StepBody(gamma=0.1, stop=False)))
    with pytest.raises(ProtocolError, match="job"):
        encode(Message(Kind.STEP, job="j" * 65, body=StepBody(gamma=0.1, stop=False)))


def test_a_message_has_the_header_s_ids_with_their_defaults() -> None:
    """Message mirrors MessageIds (the header's schema and the docs' table): same names,
    same order, same defaults."""
    fields = {f.name: f for f in dataclasses.fields(Message)}
    assert list(fields)[: len(MessageIds.model_fields)] == list(MessageIds.model_fields)
    for name, schema in MessageIds.model_fields.items():
        if name != "kind":
            assert fields[name].default == schema.default, name


def test_keys_parse_back_and_headers_must_match_their_key() -> None:
    keys = Keys("lab/inkjet")
    key = keys.layer_key(Kind.GRADIENT, "j1", 4, 2)
    assert key == "lab/inkjet/job/j1/layer/4/gradient/2"
    info = keys.parse(key)
    assert (info.kind, info.job, info.layer, info.region) == (Kind.GRADIENT, "j1", 4, 2)
    assert keys.parse(keys.layer_key(Kind.STEP, "j1", 4)).kind is Kind.STEP
    assert keys.parse(keys.ready("j1", 3)).region == 3
    assert keys.parse(keys.progress("j1")).kind is Kind.PROGRESS
    good = encode(price(layer=4, region=2))
    assert decode_job_sample(keys, key, good).region == 2
    with pytest.raises(ProtocolError, match="does not match key"):
        decode_job_sample(keys, keys.layer_key(Kind.GRADIENT, "j1", 4, 3), good)
    with pytest.raises(ProtocolError, match="does not match key"):
        decode_job_sample(keys, keys.layer_key(Kind.SUMS, "j1", 4, 2), good)
    for bad in (
        "other/job/j1/layer/0/gradient/1",
        "lab/inkjet/job/j1/layer/x/gradient/1",
        "lab/inkjet/job/j1/layer/0/sums",
        "lab/inkjet/job/j1/layer/0/nope/1",
    ):
        with pytest.raises(ProtocolError):
            keys.parse(bad)
    assert keys.worker_of(keys.worker_alive("w-1")) == "w-1"
    with pytest.raises(ValueError, match="namespace"):
        Keys("bad namespace/*")


def inbox(check=lambda m: None) -> Inbox:
    box = Inbox("j1", check, lookahead=2)
    box.begin(SolveId(0, 1))
    return box


def test_inbox_keeps_early_messages_and_drops_late_duplicate_foreign(caplog) -> None:
    caplog.set_level(logging.WARNING)
    box = inbox()
    assert box.offer(price(iteration=2))  # a fast neighbour, one iteration ahead
    assert box.offer(price(iteration=1, attempt=2))  # first prices of the next attempt
    assert not box.offer(price(iteration=5))  # implausibly far ahead
    assert not box.offer(price(iteration=2, attempt=2))  # a solve not begun is at iteration 1
    assert not box.offer(price(job="other"))
    assert box.offer(price(iteration=1))
    assert not box.offer(price(iteration=1))  # duplicate
    assert box.get(Kind.GRADIENT, 0, 1) is not None and box.get(Kind.GRADIENT, 0, 2) is not None
    box.advance(2)
    assert box.get(Kind.GRADIENT, 0, 1) is None
    assert not box.offer(price(iteration=1))  # late
    box.begin(SolveId(0, 2))
    assert box.get(Kind.GRADIENT, 0, 1) is not None  # the early one was kept
    assert box.get(Kind.GRADIENT, 0, 2) is None  # the old attempt's are gone
    assert not box.offer(price(iteration=3, attempt=1))  # late: an older attempt
    assert not box.offer(price(iteration=1, attempt=0))  # late: older still
    reasons = " ".join(r.getMessage() for r in caplog.records)
    for word in ("too far ahead", "foreign", "duplicate", "late"):
        assert word in reasons


def test_inbox_applies_the_receivers_size_check() -> None:
    box = inbox(lambda m: None if m.arrays["values"].shape == (3,) else "wrong length")
    assert not box.offer(price(values=np.zeros(4)))
    assert box.offer(price(values=np.zeros(3)))  # the real one still fits the slot


@pytest.mark.parametrize(
    ("shape", "regions", "shares", "halo"),
    [
        ((7, 16), (1, 1), [[0]], Halo.uniform(3)),
        ((7, 16), (2, 2), [[0, 1], [2, 3]], Halo.uniform(3)),
        ((7, 16), (3, 4), [[0, 1, 2, 3, 4], [5, 6, 7, 8], [9, 10, 11]], Halo.uniform(2)),
        ((7, 16), (3, 4), [[0], [1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11]], Halo.uniform(20)),
        ((7, 16), (2, 3), [[0, 5], [1, 2, 3, 4]], Halo.uniform(1)),
        ((7, 16), (3, 4), [[0, 1, 2, 3, 4], [5, 6, 7, 8], [9, 10, 11]], Halo(3, 1, 0, 2)),
        (
            (20, 17),
            (6, 6),
            RegionGrid.of(Grid(20, 17), 6, 6).tiles(Tiling(3, 3)),
            Halo(3, 1, 2, 4),
        ),
        ((20, 17), (4, 3), [[r] for r in range(12)], Halo(2, 2, 1, 3)),
    ],
)
def test_exchange_plan_fills_every_tile_with_the_right_values(
    shape: tuple[int, int], regions: tuple[int, int], shares: list[list[int]], halo: Halo
) -> None:
    """Own values plus the sources' exports give exactly the tile of a global vector: bands
    of rows, and tiles with neighbours on all sides and corners."""
    grid = Grid(*shape)
    parts = partition(grid, *regions)
    plan = ExchangePlan.build(grid, parts, shares, halo)
    values = np.random.default_rng(1).normal(size=(grid.n, 3))
    for k, held in enumerate(plan.shares):
        tile = plan.tiles[k]
        nodes = np.sort(np.concatenate([parts[j].nodes for j in held]))
        filled = np.full((tile.n, 3), np.nan)
        filled[tile.local(nodes)] = values[nodes]
        view = plan.view(k, nodes)
        for p in view.sources:
            assert plan.share_of(p) != k and k in plan.readers[p]
            place = view.imports[p]
            filled[place.positions] = values[plan.exports[p]][place.picks]
        np.testing.assert_array_equal(filled, values[tile.nodes])
        for j, rows in view.exports.items():  # what the share sends from its own vectors
            np.testing.assert_array_equal(values[nodes][rows], values[plan.exports[j]])
    for p, region in enumerate(parts):  # nothing is sent that no other tile holds
        held_elsewhere = [
            tile.contains(region.nodes)
            for k, tile in enumerate(plan.tiles)
            if k != plan.share_of(p)
        ]
        wanted = np.any(held_elsewhere, axis=0) if held_elsewhere else np.zeros(0, bool)
        np.testing.assert_array_equal(plan.exports[p], region.nodes[wanted] if wanted.size else [])


def test_exchange_plan_refuses_shares_that_do_not_cover_the_regions() -> None:
    grid = Grid(6, 6)
    parts = partition(grid, 2, 2)
    for shares in ([[0, 1], [2]], [[0, 1], [1, 2, 3]]):
        with pytest.raises(ValueError, match="exactly once"):
            ExchangePlan.build(grid, parts, shares, Halo.uniform(1))


def test_balance_is_even_deals_runs_and_keeps_owners() -> None:
    """With fewer workers than tiles (here: one region each), runs of consecutive tiles."""
    regions = [[r] for r in range(9)]
    first = balance(regions, ["a", "b", "c", "d"])
    assert [regions_of(first, w) for w in "abcd"] == [[0, 1, 2], [3, 4], [5, 6], [7, 8]]
    after = balance(regions, ["a", "c", "d"], first)
    assert [regions_of(after, w) for w in "acd"] == [[0, 1, 2], [3, 4, 5], [6, 7, 8]]
    assert balance(regions, ["a", "c", "d"], after) == after
    assert balance(regions, ["d", "c", "a"], after) == after  # the order of the list is no input
    assert set(balance([[0], [1]], ["a", "b", "c"]).values()) <= {"a", "b", "c"}
    with pytest.raises(ValueError, match="without a live worker"):
        balance(regions, [])


def test_balance_gives_each_worker_one_rectangle_and_keeps_owners() -> None:
    """4 × 4 regions as 2 × 2 tiles: every region assigned, each worker one tile, the same
    assignment when nothing changes, and tiles stay where they were when a worker leaves."""
    grid = Grid(16, 16)
    regions = RegionGrid.of(grid, 4, 4)
    tiles = regions.tiles(Tiling(2, 2))
    assert tiles == [[0, 1, 4, 5], [2, 3, 6, 7], [8, 9, 12, 13], [10, 11, 14, 15]]
    first = balance(tiles, ["w3", "w1", "w0", "w2"])
    assert sorted(first) == list(range(16))
    assert sorted(regions_of(first, w) for w in ("w0", "w1", "w2", "w3")) == tiles
    assert balance(tiles, ["w0", "w1", "w2", "w3"], first) == first
    moved = balance(regions.tiles(Tiling(1, 3)), ["w0", "w2", "w3"], first)
    assert sorted(moved) == list(range(16))
    assert [regions_of(moved, w) for w in ("w0", "w2", "w3")] == regions.tiles(Tiling(1, 3))
    assert balance(regions.tiles(Tiling(1, 3)), ["w0", "w2", "w3"], moved) == moved


def test_session_settings_read_flags_lists_and_reject_bad_endpoints(monkeypatch) -> None:
    monkeypatch.setenv("INKJET_CONNECT", "tcp/127.0.0.1:1,tcp/127.0.0.1:2")
    monkeypatch.setenv("INKJET_NAMESPACE", "lab")
    settings = SessionSettings()
    assert settings.connect == ["tcp/127.0.0.1:1", "tcp/127.0.0.1:2"]
    assert settings.keys.ns == "lab"
    with pytest.raises(ValueError, match="not a Zenoh endpoint"):
        SessionSettings(connect=["127.0.0.1:7447"])
    with pytest.raises(ValueError, match="namespace"):
        SessionSettings(namespace="a b")
