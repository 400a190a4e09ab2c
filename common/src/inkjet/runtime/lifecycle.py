"""What every service process does at start and on SIGTERM: log lines, a stop event."""

from __future__ import annotations

import logging
import os
import signal
import threading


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
