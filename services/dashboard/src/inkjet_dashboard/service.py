"""The dashboard service: a Zenoh session in the ``viewer`` role and an HTTPS server.

HTTPS uses the ``viewer`` certificate of ``inkjet cluster certs`` and requires a client
certificate signed by the same CA from every browser, so there is no anonymous access and
no second set of secrets: the browser shows the user's certificate, exported for it as
PKCS#12 (``inkjet cluster certs DIR --user alice --browser``).
"""

from __future__ import annotations

import asyncio
import logging
import ssl
import threading
from typing import ClassVar

from aiohttp import web
from inkjet.runtime.session import SessionSettings, close, open_session
from pydantic import Field, model_validator

from inkjet_dashboard.feed import Feed
from inkjet_dashboard.web import application

log = logging.getLogger("inkjet.dashboard")
ROLE = "viewer"


class DashboardSettings(SessionSettings):
    """Dashboard settings (flags or INKJET_* variables)."""

    certificate_role: ClassVar[str] = ROLE

    http_host: str = Field(
        "127.0.0.1",
        description="Address the HTTPS server binds to (env INKJET_HTTP_HOST); 127.0.0.1 "
        "keeps it on this machine, 0.0.0.0 opens it to the network",
    )
    http_port: int = Field(
        8443, ge=0, le=65535, description="HTTPS port; 0 picks a free one (env INKJET_HTTP_PORT)"
    )

    @model_validator(mode="after")
    def _needs_certificates(self) -> DashboardSettings:
        if self.certs is None:
            raise ValueError(
                "the dashboard needs the cluster's certificates (--certs or INKJET_CERTS): it "
                "serves HTTPS only, to browsers that show a user's certificate"
            )
        return self


def tls_context(settings: DashboardSettings) -> ssl.SSLContext:
    """The server side of HTTPS: the viewer's certificate, and browsers' checked by the CA."""
    identity = settings.identity
    assert identity is not None  # the validator requires certificates
    context = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH, cafile=str(identity.ca))
    context.load_cert_chain(str(identity.certificate), str(identity.key))
    context.verify_mode = ssl.CERT_REQUIRED
    context.minimum_version = ssl.TLSVersion.TLSv1_2
    return context


async def run(settings: DashboardSettings, stop: threading.Event) -> None:
    session = open_session(settings, ROLE)
    feed = Feed(session, settings.keys, settings.limits)
    feed.start(asyncio.get_running_loop())
    runner = web.AppRunner(application(feed), access_log=None, shutdown_timeout=2.0)
    await runner.setup()
    try:
        site = web.TCPSite(
            runner, settings.http_host, settings.http_port, ssl_context=tls_context(settings)
        )
        await site.start()
        port = runner.addresses[0][1]
        log.info("dashboard ready: https://%s:%d/ (client certificates of the cluster's CA)",
                 settings.http_host, port)  # fmt: skip
        await asyncio.to_thread(stop.wait)
    finally:
        await runner.cleanup()
        feed.close()
        close(session, ROLE)


def serve(settings: DashboardSettings, stop: threading.Event) -> None:
    """Serve the dashboard until ``stop``."""
    try:
        asyncio.run(run(settings, stop))
    except OSError as err:
        raise ConnectionError(
            f"dashboard: cannot serve on {settings.http_host}:{settings.http_port} ({err}); "
            "pick another port with --http-port / INKJET_HTTP_PORT"
        ) from None
