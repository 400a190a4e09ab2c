"""A Zenoh router in a Python process, so a cluster needs no separate zenohd binary."""

from __future__ import annotations

import logging
import threading
from pathlib import Path

import zenoh
from inkjet.runtime.access import access_control
from inkjet.runtime.keys import DEFAULT_USER, Keys
from inkjet.runtime.session import (
    CERTS_FIELD,
    DEFAULT_ENDPOINT,
    LEASE_FIELD,
    SHARED_MEMORY_FIELD,
    ZENOH_CONFIG_FIELD,
    Endpoints,
    Names,
    ZenohFile,
    close,
    require_tls,
    zenoh_config,
)
from pydantic import Field, model_validator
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
    certs: Path | None = CERTS_FIELD
    shared_memory: bool = SHARED_MEMORY_FIELD
    namespace: str = Field(
        "inkjet", description="Key prefix the access control grants (env INKJET_ROUTER_NAMESPACE)"
    )
    users: Names = Field(
        [DEFAULT_USER],
        description="Client users admitted, each with a certificate of its name; 'admin' "
        "always is (env INKJET_ROUTER_USERS, comma-separated)",
    )

    @model_validator(mode="after")
    def _check_tls(self) -> RouterSettings:
        require_tls(self.listen, self.certs, "router")
        return self


def open_router(settings: RouterSettings) -> zenoh.Session:
    """A router session; refuses to start if an endpoint is taken or invalid."""
    identity = require_tls(settings.listen, settings.certs, "router")
    access = access_control(Keys(settings.namespace), settings.users) if identity else None
    config = zenoh_config(
        "router",
        [],
        settings.listen,
        settings.lease_ms,
        settings.zenoh_config,
        identity,
        access,
        settings.shared_memory,
    )
    try:
        session = zenoh.open(config)
    except zenoh.ZError as err:
        raise ConnectionError(
            f"router: cannot listen on {', '.join(settings.listen)} ({err}); "
            "is another router already running there? (with certificates: is the access "
            "control or a certificate file unreadable?)"
        ) from None
    log.info(
        "router %s listening on %s (%s)",
        session.zid(),
        ", ".join(settings.listen),
        "mutual TLS, access control by role" if identity else "plain TCP: no authentication",
    )
    return session


def run_router(settings: RouterSettings, stop: threading.Event) -> None:
    """Route until ``stop`` is set."""
    session = open_router(settings)
    try:
        stop.wait()
    finally:
        close(session, "router")
