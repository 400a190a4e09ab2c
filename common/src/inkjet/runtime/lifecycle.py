"""What every service process does at start and on SIGTERM: log lines, a stop event."""

from __future__ import annotations

import logging
import os
import signal
import sys
import threading
from collections.abc import Callable
from typing import TypeVar

from pydantic import ValidationError

from inkjet.errors import describe

Settings = TypeVar("Settings")


def setup_logging() -> None:
    """One line per event on stderr, with the service name; level from INKJET_LOG_LEVEL."""
    logging.basicConfig(
        level=os.environ.get("INKJET_LOG_LEVEL", "INFO").upper(),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )


def install_stop_handlers() -> threading.Event:
    """An event set by SIGTERM or SIGINT, so the main loop can close its session and exit."""
    stop = threading.Event()

    def handler(signum: int, _frame: object) -> None:
        logging.getLogger("inkjet.runtime").info(
            "received %s, shutting down", signal.Signals(signum).name
        )
        stop.set()

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)
    return stop


def run_service(
    name: str,
    settings_type: type[Settings],
    serve: Callable[[Settings, threading.Event], None],
    argv: list[str] | None = None,
) -> None:
    """Read flags / INKJET_* variables into ``settings_type`` and serve until SIGTERM or SIGINT.

    Bad settings or an unreachable router end in one log line, never a traceback.

    Exit codes: 0 after SIGTERM/SIGINT, 2 for bad flags or variables, 1 when the router
    cannot be reached (a container restart policy then tries again).
    """
    setup_logging()
    log = logging.getLogger(f"inkjet.{name}")
    try:
        settings = settings_type(  # type: ignore[call-arg]
            _cli_parse_args=argv if argv is not None else True, _cli_prog_name=name
        )
    except ValidationError as err:
        log.error("%s: bad settings: %s", name, "; ".join(describe(err).splitlines()))
        sys.exit(2)
    try:
        serve(settings, install_stop_handlers())
    except ConnectionError as err:
        log.error("%s", err)
        sys.exit(1)
