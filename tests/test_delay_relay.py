"""The delaying TCP relay that stands in for link latency (benchmarks/delay_relay.py): every
byte arrives, in order, both ways at once, never before its delay, and a half-close passes."""

from __future__ import annotations

import socket
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from delay_relay import DelayRelay

DELAY = 0.002


@pytest.fixture
def echo() -> Iterator[int]:
    """An echo server on loopback that closes its side when the client has closed its own."""
    server = socket.create_server(("127.0.0.1", 0))

    def serve() -> None:
        connection, _ = server.accept()
        with connection:
            while data := connection.recv(1 << 16):
                connection.sendall(data)

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    yield server.getsockname()[1]
    server.close()


def test_every_byte_comes_back_in_order_and_never_early(echo: int) -> None:
    relay = DelayRelay(echo, DELAY)
    relay.start()
    try:
        payload = np.random.default_rng(5).bytes(6 << 20)
        with socket.create_connection(("127.0.0.1", relay.port)) as client:
            started = time.monotonic()
            client.sendall(b"!")
            assert client.recv(1) == b"!"
            assert time.monotonic() - started >= 2 * DELAY  # there and back, each delayed

            received = bytearray()

            def read() -> None:
                while len(received) < len(payload):
                    received.extend(client.recv(1 << 20))

            reader = threading.Thread(target=read)
            reader.start()  # both directions carry data at once
            client.sendall(payload)
            reader.join(timeout=60)
            assert bytes(received) == payload
            client.shutdown(socket.SHUT_WR)
            assert client.recv(1) == b""  # the server saw our end and closed its own
        assert relay.late and min(relay.late) >= 0.0
    finally:
        relay.stop()


def test_a_connection_to_nothing_is_refused_and_the_relay_goes_on(echo: int) -> None:
    dead = socket.create_server(("127.0.0.1", 0))
    port = dead.getsockname()[1]
    dead.close()  # nothing listens there now
    relay = DelayRelay(port, DELAY)
    relay.start()
    try:
        with socket.create_connection(("127.0.0.1", relay.port)) as client:
            client.settimeout(15)
            assert client.recv(1) == b""
        relay.target_port = echo
        with socket.create_connection(("127.0.0.1", relay.port)) as client:
            client.sendall(b"ok")
            assert client.recv(2) == b"ok"
    finally:
        relay.stop()


def test_a_new_delay_applies_to_an_open_connection(echo: int) -> None:
    relay = DelayRelay(echo, 0.0)
    relay.start()
    try:
        with socket.create_connection(("127.0.0.1", relay.port)) as client:
            client.sendall(b"a")
            assert client.recv(1) == b"a"
            relay.delay = 5 * DELAY  # as a benchmark changes it between jobs
            started = time.monotonic()
            client.sendall(b"b")
            assert client.recv(1) == b"b"
            assert time.monotonic() - started >= 10 * DELAY
    finally:
        relay.stop()
