"""A TCP relay that delays every chunk by a fixed time in each direction.

This machine's kernel has no ``netem`` qdisc, so link latency between worker hosts is added
in user space: workers connect to the relay, the relay connects to the router, and each
chunk read on one side is written to the other ``delay`` seconds later (order kept)::

    relay = DelayRelay(target_port=7447, delay=0.001)   # then connect to relay.port
    relay.start(); ...; relay.stop()

Each direction of a connection has a reader thread and a writer thread: the reader takes
what arrived (up to 1 MiB at a time) and stamps it, the writer sleeps until the oldest chunk
is due and then sends every chunk that is due in one call. Blocking sockets and sleeps with
a 1 µs timer slack keep the added delay within tens of microseconds of ``delay`` even at
0.1 ms, and copy at memory speed, so the relay itself neither rounds a short delay up to
an event loop's millisecond nor caps a tile's megabytes per iteration (``late`` records how
far behind its due time each chunk went out).

Either side may be in a network namespace (``ip netns``; needs root): the relay listens in
``listen_netns`` and connects out from ``target_netns``, so one relay in this process can
sit on an emulated host's link (``tests/netns.py``) or let this process reach a host it
has no route to.
"""

from __future__ import annotations

import collections
import contextlib
import ctypes
import os
import socket
import threading
import time
from collections.abc import Callable
from typing import TypeVar

CLONE_NEWNET = 0x40000000
PR_SET_TIMERSLACK = 29
CHUNK_BYTES = 1 << 20
CONNECT_TIMEOUT_S = 10.0
T = TypeVar("T")


def _libc() -> ctypes.CDLL:
    return ctypes.CDLL(None, use_errno=True)


def enter_netns(name: str) -> None:
    """Move the calling thread (only it) into the network namespace ``name``."""
    fd = os.open(f"/run/netns/{name}", os.O_RDONLY)
    try:
        if _libc().setns(fd, CLONE_NEWNET) != 0:
            err = ctypes.get_errno()
            raise OSError(err, f"cannot enter network namespace {name}: {os.strerror(err)}")
    finally:
        os.close(fd)


def in_netns(name: str | None, make: Callable[[], T]) -> T:
    """``make()`` run in a thread inside ``name`` (here if None): its sockets stay there."""
    if name is None:
        return make()
    result: list[T] = []
    failure: list[BaseException] = []

    def run() -> None:
        try:
            enter_netns(name)
            result.append(make())
        except BaseException as err:
            failure.append(err)

    thread = threading.Thread(target=run)
    thread.start()
    thread.join()
    if failure:
        raise failure[0]
    return result[0]


def _close(sock: socket.socket) -> None:
    """Wake whoever blocks on ``sock`` and close it; it may be closed already."""
    with contextlib.suppress(OSError):
        sock.shutdown(socket.SHUT_RDWR)
    sock.close()


class _Pipe:
    """One direction of a connection: chunks read from ``source`` go to ``sink`` ``delay``
    seconds after they arrived."""

    def __init__(
        self,
        source: socket.socket,
        sink: socket.socket,
        relay: DelayRelay,
        ended: Callable[[bool], None],
    ) -> None:
        self.source, self.sink, self.relay = source, sink, relay  # relay.delay may change
        self._ended = ended  # called once by the writer: True if the link broke
        self._chunks: collections.deque[tuple[float, bytes | None]] = collections.deque()
        self._ready = threading.Condition()
        self.threads = [
            threading.Thread(target=self._read, daemon=True),
            threading.Thread(target=self._write, daemon=True),
        ]
        for thread in self.threads:
            thread.start()

    def _put(self, chunk: bytes | None) -> None:
        with self._ready:
            self._chunks.append((time.monotonic() + self.relay.delay, chunk))
            self._ready.notify()

    def _read(self) -> None:
        buffer = bytearray(CHUNK_BYTES)
        with contextlib.suppress(OSError):
            while n := self.source.recv_into(buffer):
                self._put(bytes(buffer[:n]))
        self._put(None)  # the end: the far side is told once everything before it is out

    def _write(self) -> None:
        _libc().prctl(PR_SET_TIMERSLACK, 1000, 0, 0, 0)  # ns: sleeps wake on time
        while True:
            with self._ready:
                while not self._chunks:
                    self._ready.wait()
                due = self._chunks[0][0]
            wait = due - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            now = time.monotonic()
            out, end = [], False
            with self._ready:
                while self._chunks and self._chunks[0][0] <= now:
                    stamp, chunk = self._chunks.popleft()
                    self.relay.late.append(now - stamp)
                    if chunk is None:
                        end = True
                        break
                    out.append(chunk)
            try:
                if out:
                    self.sink.sendall(b"".join(out) if len(out) > 1 else out[0])
                if end:
                    self.sink.shutdown(socket.SHUT_WR)
            except OSError:
                self._ended(True)
                return
            if end:
                self._ended(False)
                return


class _Connection:
    """A relayed connection: its two pipes; both sockets closed when both ends are done or
    either breaks, so nothing blocks on a dead link."""

    def __init__(self, downstream: socket.socket, upstream: socket.socket, relay: DelayRelay):
        self.sockets = (downstream, upstream)
        self._lock = threading.Lock()
        self._open = 2
        self.pipes = [
            _Pipe(downstream, upstream, relay, self._ended),
            _Pipe(upstream, downstream, relay, self._ended),
        ]

    def _ended(self, broken: bool) -> None:
        with self._lock:
            self._open -= 1
            done = broken or self._open == 0
        if done:
            self.close()

    def close(self) -> None:
        for sock in self.sockets:
            _close(sock)

    def alive(self) -> bool:
        return any(thread.is_alive() for pipe in self.pipes for thread in pipe.threads)


class DelayRelay:
    """Forwards ``listen_host``:``port`` to ``target_host``:``target_port``, ``delay`` each way
    (which may be changed while it runs: it applies to the chunks read from then on)."""

    def __init__(
        self,
        target_port: int,
        delay: float,
        target_host: str = "127.0.0.1",
        listen_host: str = "127.0.0.1",
        listen_netns: str | None = None,
        target_netns: str | None = None,
    ) -> None:
        self.target_port, self.delay, self.target_host = target_port, delay, target_host
        self.target_netns = target_netns
        self._listener = in_netns(listen_netns, lambda: socket.create_server((listen_host, 0)))
        self.port: int = self._listener.getsockname()[1]
        self._accepting = threading.Thread(target=self._accept, daemon=True)
        self._lock = threading.Lock()
        self._connections: list[_Connection] = []
        self._stopping = False
        self.late: collections.deque[float] = collections.deque(maxlen=100_000)
        """How long after its due time each chunk was written: the relay's own delay."""

    def start(self) -> None:
        self._accepting.start()

    def stop(self) -> None:
        with self._lock:
            self._stopping = True
        _close(self._listener)
        self._accepting.join(timeout=10)
        for connection in self._connections:
            connection.close()
            for pipe in connection.pipes:
                for thread in pipe.threads:
                    thread.join(timeout=10)

    def _accept(self) -> None:
        """The accepting thread, in ``target_netns``: the connections out are made there."""
        if self.target_netns is not None:
            enter_netns(self.target_netns)
        while True:
            try:
                downstream, _ = self._listener.accept()
            except OSError:  # stopped
                return
            try:
                upstream = socket.create_connection(
                    (self.target_host, self.target_port), timeout=CONNECT_TIMEOUT_S
                )
            except OSError:  # the far side is unreachable (or cut): refuse this one
                _close(downstream)
                continue
            upstream.settimeout(None)
            for sock in (downstream, upstream):
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            with self._lock:
                if self._stopping:
                    _close(downstream)
                    _close(upstream)
                    return
                # a link that flaps reconnects each time: forget the connections that ended
                self._connections = [c for c in self._connections if c.alive()]
                self._connections.append(_Connection(downstream, upstream, self))
