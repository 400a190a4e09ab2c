"""A Zenoh router in a Python process, so a cluster needs no separate zenohd binary."""

from __future__ import annotations

import logging
import threading

import zenoh
from inkjet.runtime.session import (
    DEFAULT_ENDPOINT,
    LEASE_FIELD,
    ZENOH_CONFIG_FIELD,
    Endpoints,
    ZenohFile,
    close,
    zenoh_config,
)
from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

log = logging.getLogger("inkjet.router")


class RouterSettings(BaseSettings):
    """Where the router listens (flags or INKJET_ROUTER_* variables)."""

    model_config = SettingsConfigDict(
        env_prefix="INKJET_ROUTER_", extra="ignore", cli_kebab_case=True
    )

    listen: Endpoints = Field(
        [DEFAULT_ENDPOINT],
        description="Endpoints the router listens on, comma-separated (env INKJET_ROUTER_LISTEN)",
    )
    lease_ms: int = LEASE_FIELD
    zenoh_config: ZenohFile = ZENOH_CONFIG_FIELD


def open_router(settings: RouterSettings) -> zenoh.Session:
    """A router session; refuses to start if an endpoint is taken or invalid."""
    config = zenoh_config("router", [], settings.listen, settings.lease_ms, settings.zenoh_config)
    try:
        session = zenoh.open(config)
    except zenoh.ZError as err:
        raise ConnectionError(
            f"router: cannot listen on {', '.join(settings.listen)} ({err}); "
            "is another router already running there?"
        ) from None
    log.info("router %s listening on %s", session.zid(), ", ".join(settings.listen))
    return session


def run_router(settings: RouterSettings, stop: threading.Event) -> None:
    """Route until ``stop`` is set."""
    session = open_router(settings)
    try:
        stop.wait()
    finally:
        close(session, "router")
