"""Sessions: retrying until a router is there, clear failures, SIGTERM closes the session."""

from __future__ import annotations

import logging
import threading

import pytest
import zenoh
from helpers import wait_until
from inkjet.runtime.processes import free_port, spawn
from inkjet.runtime.session import SessionSettings, close, open_session
from inkjet_coordinator.membership import Membership
from inkjet_router.service import RouterSettings, open_router

pytestmark = pytest.mark.cluster


def test_a_session_retries_until_the_router_comes_up(caplog) -> None:
    caplog.set_level(logging.WARNING)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    settings = SessionSettings(connect=[endpoint], open_attempts=200, retry_seconds=0.1)
    opened: list[zenoh.Session] = []
    thread = threading.Thread(target=lambda: opened.append(open_session(settings, "late")))
    thread.start()
    wait_until(
        lambda: any("cannot reach" in r.getMessage() for r in caplog.records), "a retry log line"
    )
    assert endpoint in caplog.records[0].getMessage()
    router = open_router(RouterSettings(listen=[endpoint]))
    thread.join(timeout=60)
    assert opened and not opened[0].is_closed()
    close(opened[0], "late")
    close(router, "router")


def test_a_missing_router_ends_in_an_error_naming_the_endpoint() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    settings = SessionSettings(connect=[endpoint], open_attempts=2, retry_seconds=0.05)
    with pytest.raises(ConnectionError, match=f"no Zenoh router at {endpoint}"):
        open_session(settings, "nobody")


def test_a_router_refuses_a_taken_port() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    first = open_router(RouterSettings(listen=[endpoint]))
    with pytest.raises(ConnectionError, match="another router"):
        open_router(RouterSettings(listen=[endpoint]))
    close(first, "router")


@pytest.mark.parametrize("mode", ["client", "peer"])
def test_sigterm_closes_a_service_session_and_drops_its_token(tmp_path, mode: str) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = open_router(RouterSettings(listen=[endpoint]))
    settings = SessionSettings(connect=[endpoint], namespace="sigterm")
    session = open_session(settings, "watcher")
    membership = Membership(session, settings.keys)
    log = tmp_path / "worker.log"
    worker = spawn(
        "worker",
        {
            "INKJET_CONNECT": endpoint,
            "INKJET_NAMESPACE": "sigterm",
            "INKJET_WORKER_ID": "w-term",
            "INKJET_MODE": mode,
        },
        log,
    )
    try:
        wait_until(lambda: membership.live() == ["w-term"], "the worker's token")
        worker.terminate()
        assert worker.wait(timeout=30) == 0
        wait_until(lambda: membership.live() == [], "the token to go")
        text = log.read_text()
        assert "received SIGTERM" in text and "Zenoh session closed" in text
        assert f"{mode} mode" in text
    finally:
        if worker.poll() is None:
            worker.kill()
        membership.close()
        close(session, "watcher")
        close(router, "router")
