"""A TCP relay that delays every chunk by a fixed time in each direction.

This machine's kernel has no ``netem`` qdisc, so link latency between worker hosts is added
in user space: workers connect to the relay, the relay connects to the router, and each
chunk read on one side is written to the other ``delay`` seconds later (order kept)::

    relay = DelayRelay(target_port=7447, delay=0.001)   # then connect to relay.port
    relay.start(); ...; relay.stop()

Either side may be in a network namespace (``ip netns``; needs root): the relay listens in
``listen_netns`` and connects out from ``target_netns``, so one relay in this process can
sit on an emulated host's link (``tests/netns.py``) or let this process reach a host it
has no route to.
"""

from __future__ import annotations

import asyncio
import collections
import ctypes
import os
import socket
import threading
from collections.abc import Callable
from typing import TypeVar

CLONE_NEWNET = 0x40000000
T = TypeVar("T")


def enter_netns(name: str) -> None:
    """Move the calling thread (only it) into the network namespace ``name``."""
    libc = ctypes.CDLL(None, use_errno=True)
    fd = os.open(f"/run/netns/{name}", os.O_RDONLY)
    try:
        if libc.setns(fd, CLONE_NEWNET) != 0:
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


class DelayRelay:
    """Forwards ``listen_host``:``port`` to ``target_host``:``target_port``, ``delay`` each way."""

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
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._server: asyncio.AbstractServer | None = None
        self.late: collections.deque[float] = collections.deque(maxlen=100_000)
        """How long after its due time each chunk was written: the relay's own delay."""

    def _run(self) -> None:
        """The loop's thread, in ``target_netns``: the connections out are made there."""
        if self.target_netns is not None:
            enter_netns(self.target_netns)
        self._loop.run_forever()

    def start(self) -> None:
        self._thread.start()
        future = asyncio.run_coroutine_threadsafe(self._serve(), self._loop)
        self._server = future.result(timeout=10)

    def stop(self) -> None:
        async def shut() -> None:
            assert self._server is not None
            self._server.close()
            tasks = [t for t in asyncio.all_tasks() if t is not asyncio.current_task()]
            for task in tasks:
                task.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)

        asyncio.run_coroutine_threadsafe(shut(), self._loop).result(timeout=10)
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(timeout=10)

    async def _serve(self) -> asyncio.AbstractServer:
        return await asyncio.start_server(self._connection, sock=self._listener)

    async def _connection(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter):
        try:
            up_reader, up_writer = await asyncio.open_connection(self.target_host, self.target_port)
        except OSError:  # the far side is unreachable (or cut): refuse this one
            writer.close()
            return
        try:
            await asyncio.gather(
                self._pipe(reader, up_writer), self._pipe(up_reader, writer), return_exceptions=True
            )
        except asyncio.CancelledError:  # stopping: end quietly, the sockets are closed below
            up_writer.close()
            writer.close()

    async def _pipe(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        """Copy chunks, each written ``delay`` after it was read; a queue keeps their order."""
        loop = asyncio.get_running_loop()
        queue: asyncio.Queue[tuple[float, bytes]] = asyncio.Queue()

        async def send() -> None:
            while True:
                due, chunk = await queue.get()
                if not chunk:
                    writer.close()
                    return
                wait = due - loop.time()
                if wait > 0:
                    await asyncio.sleep(wait)
                self.late.append(loop.time() - due)
                writer.write(chunk)
                await writer.drain()

        sender = asyncio.create_task(send())
        try:
            while chunk := await reader.read(1 << 16):
                queue.put_nowait((loop.time() + self.delay, chunk))
        finally:
            queue.put_nowait((loop.time(), b""))
            await sender
