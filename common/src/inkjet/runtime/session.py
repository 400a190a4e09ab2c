"""Opening Zenoh sessions the same way in every role, and publishing what must arrive.

Settings come from flags or ``INKJET_*`` environment variables (pydantic-settings).
Multicast scouting is always off: a session only talks to the endpoints it is given, so a
cluster on loopback never sends a packet anywhere else. A wrong or missing router is
reported with the endpoint and retried, instead of failing with a bare Zenoh error.
"""

from __future__ import annotations

import json
import logging
import re
import time
from pathlib import Path
from typing import Annotated, Any, ClassVar, Literal

import zenoh
from pydantic import AfterValidator, BeforeValidator, Field, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from inkjet.runtime.access import access_control
from inkjet.runtime.certs import Identity, check_user
from inkjet.runtime.keys import DEFAULT_USER, Keys
from inkjet.runtime.wire import Limits, Message, encode

log = logging.getLogger(__name__)

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
_ENDPOINT = re.compile(r"^(tcp|udp|tls|quic|ws|unixsock-stream)/\S+$")


def _split(value: Any) -> Any:
    if isinstance(value, str):
        return [part.strip() for part in value.split(",") if part.strip()]
    return value


def _check_endpoints(value: list[str]) -> list[str]:
    for endpoint in value:
        if not _ENDPOINT.match(endpoint):
            raise ValueError(
                f"{endpoint!r} is not a Zenoh endpoint like {DEFAULT_ENDPOINT} (protocol/host:port)"
            )
    return value


Endpoints = Annotated[
    list[str], NoDecode, BeforeValidator(_split), AfterValidator(_check_endpoints)
]
"""Endpoints from a flag or env variable: a comma-separated list or repeated flags."""

Names = Annotated[list[str], NoDecode, BeforeValidator(_split)]
"""Names from a flag or env variable: a comma-separated list or repeated flags."""


def _check_zenoh_file(path: Path | None) -> Path | None:
    if path is not None:
        try:
            zenoh.Config.from_file(str(path))
        except (zenoh.ZError, OSError) as err:
            raise ValueError(
                f"{path} is not a readable Zenoh configuration (JSON5): {err}"
            ) from None
    return path


ZenohFile = Annotated[Path | None, AfterValidator(_check_zenoh_file)]
"""A site's Zenoh configuration file, which this process's own settings are laid over."""

ZENOH_CONFIG_FIELD = Field(
    None,
    description="Zenoh configuration file (JSON5) for site settings (timeouts, TLS, "
    "interfaces …); this service's own settings (mode, endpoints, lease, scouting) are "
    "laid over it (env INKJET_ZENOH_CONFIG)",
)

CERTS_FIELD = Field(
    None,
    description="Directory of the cluster's certificates (ca.pem, and this role's .pem and "
    ".key, from `inkjet cluster certs`): every link is then mutual TLS, on tls/ endpoints "
    "only (env INKJET_CERTS)",
)


def require_tls(endpoints: list[str], certs: Path | None, role: str) -> Identity | None:
    """With certificates, the role's identity; refuses any endpoint that is not tls/."""
    if certs is None:
        secure = [e for e in endpoints if e.startswith("tls/")]
        if secure:
            raise ValueError(
                f"{', '.join(secure)} needs certificates: give their directory "
                "(--certs or INKJET_CERTS; `inkjet cluster certs` makes them)"
            )
        return None
    plain = [e for e in endpoints if not e.startswith("tls/")]
    if plain:
        raise ValueError(
            f"with certificates every endpoint must be tls/…: {', '.join(plain)} would "
            "carry the cluster's traffic unencrypted and unauthenticated"
        )
    return Identity.of(certs, role)


SHARED_MEMORY_FIELD = Field(
    True,
    description="Let Zenoh pass payloads of 3 KiB or more to processes on this host through "
    "/dev/shm (files only this user can read) instead of the link; turn it off across "
    "containers, which do not share /dev/shm (env INKJET_SHARED_MEMORY)",
)


LEASE_FIELD = Field(
    3000,
    ge=500,
    le=600_000,
    description="Zenoh link lease (ms): a silent "
    "process is declared gone, and its regions reassigned, after about this "
    "long",
)


class SessionSettings(BaseSettings):
    """How a service reaches the Zenoh network (shared by every service's settings)."""

    model_config = SettingsConfigDict(
        env_prefix="INKJET_", extra="ignore", cli_kebab_case=True, cli_implicit_flags=True
    )

    certificate_role: ClassVar[str] = "client"
    """The common name of the certificate this kind of process presents."""

    mode: Literal["client", "peer"] = Field(
        "client",
        description="Zenoh mode: 'client' routes everything through the router; "
        "'peer' also links peers directly (they listen on --listen)",
    )
    connect: Endpoints = Field(
        [DEFAULT_ENDPOINT],
        description="Router endpoint(s), comma-separated, e.g. "
        "tcp/127.0.0.1:7447 (env INKJET_CONNECT)",
    )
    listen: Endpoints = Field(
        [],
        description="Endpoints this session listens on, comma-separated; peer mode "
        "defaults to tcp/127.0.0.1:0",
    )
    namespace: Annotated[str, AfterValidator(lambda ns: Keys(ns).ns)] = Field(
        "inkjet",
        description="Key-expression prefix of every message, so clusters can share "
        "a router (env INKJET_NAMESPACE)",
    )
    lease_ms: int = LEASE_FIELD
    zenoh_config: ZenohFile = ZENOH_CONFIG_FIELD
    certs: Path | None = CERTS_FIELD
    user: str = Field(
        DEFAULT_USER,
        description="A client's user: its certificate (USER.pem, USER.key in --certs) and "
        "the owner of the jobs it submits; 'admin' may act on every job (env INKJET_USER)",
    )
    shared_memory: bool = SHARED_MEMORY_FIELD
    open_attempts: int = Field(
        30, ge=1, description="How often to try reaching the router before giving up"
    )
    retry_seconds: float = Field(
        1.0, gt=0, description="Pause between attempts to reach the router"
    )
    max_message_mb: float = Field(
        256.0, gt=0, description="Larger received messages are dropped unread"
    )

    @model_validator(mode="after")
    def _check_tls(self) -> SessionSettings:
        check_user(self.user)
        require_tls(self.connect + self.listen, self.certs, self.certificate_name)
        return self

    @property
    def certificate_name(self) -> str:
        """The common name (and file name) of the certificate this process presents."""
        return self.user if self.certificate_role == "client" else self.certificate_role

    @property
    def identity(self) -> Identity | None:
        return require_tls(self.connect + self.listen, self.certs, self.certificate_name)

    @property
    def keys(self) -> Keys:
        return Keys(self.namespace)

    @property
    def limits(self) -> Limits:
        return Limits(max_bytes=int(self.max_message_mb * 2**20))


def zenoh_config(
    mode: str,
    connect: list[str],
    listen: list[str],
    lease_ms: int,
    base: Path | None = None,
    identity: Identity | None = None,
    access: dict[str, Any] | None = None,
    shared_memory: bool = True,
) -> zenoh.Config:
    """The session's configuration: ``base`` (a site's file) with this process's on top.

    With an ``identity`` every link is mutual TLS and nothing else; ``access`` is an
    ``access_control`` section (:mod:`inkjet.runtime.access`) for those who accept links.
    """
    config = zenoh.Config.from_file(str(base)) if base else zenoh.Config()
    config.insert_json5("transport/shared_memory/enabled", json.dumps(shared_memory))
    if identity is not None:
        config.insert_json5("transport/link/protocols", json.dumps(["tls"]))
        tls = {
            "root_ca_certificate": str(identity.ca),
            "enable_mtls": True,
            "verify_name_on_connect": True,
            "connect_certificate": str(identity.certificate),
            "connect_private_key": str(identity.key),
            "listen_certificate": str(identity.certificate),
            "listen_private_key": str(identity.key),
        }
        config.insert_json5("transport/link/tls", json.dumps(tls))
    if access is not None:
        config.insert_json5("access_control", json.dumps(access))
    config.insert_json5("mode", json.dumps(mode))
    config.insert_json5("connect/endpoints", json.dumps(connect))
    config.insert_json5("listen/endpoints", json.dumps(listen))
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("transport/link/tx/lease", str(lease_ms))
    return config


def open_session(
    settings: SessionSettings, role: str, mode: Literal["client", "peer"] | None = None
) -> zenoh.Session:
    """Open a session, retrying with a clear log line while the router cannot be reached.

    ``mode`` overrides the settings' (a peer that cannot reach its peers goes client).
    """
    mode = mode or settings.mode
    identity = settings.identity
    scheme = "tls" if identity else "tcp"
    listen = settings.listen or ([f"{scheme}/127.0.0.1:0"] if mode == "peer" else [])
    # a secure peer accepts links from other peers, so it enforces the router's rules too
    access = access_control(settings.keys, peer=True) if identity and mode == "peer" else None
    config = zenoh_config(
        mode,
        settings.connect,
        listen,
        settings.lease_ms,
        settings.zenoh_config,
        identity,
        access,
        settings.shared_memory,
    )
    where = ", ".join(settings.connect) or "(no endpoint)"
    for attempt in range(1, settings.open_attempts + 1):
        try:
            session = zenoh.open(config)
        except zenoh.ZError as err:
            if attempt == settings.open_attempts:
                raise ConnectionError(
                    f"{role}: no Zenoh router at {where} after {attempt} attempts ({err}). "
                    "Check that the router runs and that INKJET_CONNECT / --connect names "
                    "its endpoint."
                ) from None
            log.warning(
                "%s: cannot reach a Zenoh router at %s (%s); retrying in %.1f s (attempt %d of %d)",
                role,
                where,
                err,
                settings.retry_seconds,
                attempt,
                settings.open_attempts,
            )
            time.sleep(settings.retry_seconds)
            continue
        log.info(
            "%s: Zenoh session %s open (%s mode, connected to %s)",
            role,
            session.zid(),
            mode,
            where,
        )
        return session
    raise AssertionError("unreachable")


def publish(session: zenoh.Session, key: str, message: Message) -> None:
    """Put a message that must arrive: reliable, and blocking rather than dropping when congested.

    Not ``express``: on loopback it costs ~85 µs more per put and saves no latency.
    """
    session.put(key, encode(message), congestion_control=zenoh.CongestionControl.BLOCK)


def publish_message(session: zenoh.Session, keys: Keys, message: Message) -> None:
    """:func:`publish` ``message`` on its own key (:meth:`Keys.of_message`)."""
    publish(session, keys.of_message(message), message)


def close(session: zenoh.Session, role: str) -> None:
    """Close explicitly, so peers see tokens vanish now rather than after the lease."""
    if not session.is_closed():
        session.close()
        log.info("%s: Zenoh session closed", role)
