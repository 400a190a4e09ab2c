"""How a command reaches a cluster: the connection options, declared once for every command.

A command decorated with :func:`connects` takes one ``connection: Connection`` parameter;
the decorator gives it ``--endpoint``, ``--namespace``, ``--certs``, ``--user`` and
``--timeout``. Without them it uses the cluster recorded in ``.inkjet/cluster.json`` by
``inkjet cluster up``, else tcp/127.0.0.1:7447.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, fields
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from inkjet.cli.common import LOCAL_CLUSTER, fail, reported

if TYPE_CHECKING:
    import numpy as np

if TYPE_CHECKING:  # loaded when a command connects, not for --help
    import zenoh

    from inkjet.runtime.client import Client
    from inkjet.runtime.messages import Action
    from inkjet.runtime.session import SessionSettings

OPTIONS: dict[str, Any] = {
    "endpoint": Annotated[
        str | None,
        typer.Option(
            envvar="INKJET_CONNECT",
            help="Zenoh router endpoint(s) of the cluster, comma-separated "
            "(default: the cluster in .inkjet/cluster.json, else tcp/127.0.0.1:7447).",
        ),
    ],
    "namespace": Annotated[
        str | None,
        typer.Option(
            envvar="INKJET_NAMESPACE",
            help="Key-expression namespace of the cluster (default: the "
            "one in .inkjet/cluster.json, else 'inkjet').",
        ),
    ],
    "certs": Annotated[
        Path | None,
        typer.Option(
            envvar="INKJET_CERTS",
            help="Directory with the cluster's ca.pem and a client certificate (client.pem, "
            "client.key) for a tls/ endpoint (default: the cluster in .inkjet/cluster.json).",
        ),
    ],
    "user": Annotated[
        str | None,
        typer.Option(
            envvar="INKJET_USER",
            help="Your user: the client certificate USER.pem in --certs, and the owner of the "
            "jobs you submit; others' jobs are out of reach unless you are 'admin' "
            "(default: client).",
        ),
    ],
    "timeout": Annotated[
        float, typer.Option(help="Seconds to wait for the coordinator to answer.")
    ],
}
"""Each connection option's type and help, by the name of its :class:`Connection` field."""


@dataclass(frozen=True)
class Connection:
    """The cluster a command talks to and who is asking, as given on the command line."""

    endpoint: str | None
    namespace: str | None
    certs: Path | None
    user: str | None
    timeout: float

    def settings(self) -> SessionSettings:
        """Explicit option or env first, then the local cluster's record, then the defaults."""
        from inkjet.runtime.keys import DEFAULT_USER
        from inkjet.runtime.local_cluster import read_state
        from inkjet.runtime.session import DEFAULT_ENDPOINT, SessionSettings

        recorded = read_state(LOCAL_CLUSTER)
        certs = self.certs
        if recorded is not None and not self.endpoint:
            certs = certs or (Path(recorded.certs) if recorded.certs else None)
        with reported(ValueError):
            return SessionSettings(
                connect=self.endpoint or (recorded.endpoint if recorded else DEFAULT_ENDPOINT),
                namespace=self.namespace or (recorded.namespace if recorded else "inkjet"),
                certs=certs,
                user=self.user or DEFAULT_USER,
                open_attempts=3,
                retry_seconds=1.0,
            )

    @contextmanager
    def api(self) -> Iterator[tuple[zenoh.Session, Client, SessionSettings]]:
        """A session and API client; a clear error if no router or coordinator is there."""
        from inkjet.runtime.client import Client
        from inkjet.runtime.session import close, open_session

        settings = self.settings()
        with reported(ConnectionError):
            session = open_session(settings, "inkjet cli")
        try:
            client = Client(session, settings.keys, self.timeout, settings.limits, settings.user)
            if not client.coordinator_alive():
                raise fail(
                    self._not_admitted(settings)
                    or (
                        f"no coordinator is running on {', '.join(settings.connect)} (namespace "
                        f"{settings.namespace!r}); start a cluster with `inkjet cluster up`"
                    )
                )
            yield session, client, settings
        finally:
            close(session, "inkjet cli")

    def _not_admitted(self, settings: SessionSettings) -> str:
        """Why the local cluster's router may not let this user in, if that is the reason.

        The router admits the users whose certificates it found when it started; a user
        made later sees nothing at all, which looks like a stopped cluster.
        """
        from inkjet.runtime.local_cluster import read_state, running

        recorded = read_state(LOCAL_CLUSTER)
        if (
            self.endpoint
            or recorded is None
            or not recorded.users
            or settings.user in recorded.users
            or not running(recorded)
        ):
            return ""
        return (
            f"user {settings.user!r} is not admitted by the local cluster: its router admits "
            f"the users whose certificates were in {recorded.certs} when it started "
            f"({', '.join(recorded.users)}). Restart it to admit {settings.user!r}: "
            "`inkjet cluster down && inkjet cluster up` (its ports stay the same)"
        )

    def request(
        self, action: Action, **kwargs: Any
    ) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        """One API call in a session of its own, for the commands that need no more."""
        with self.api() as (_, client, _settings):
            return call(client, action, **kwargs)


def call(
    client: Client, action: Action, **kwargs: Any
) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """One API call; the coordinator's refusal or absence is the user's error message."""
    from inkjet.runtime.client import NoCoordinator, Refused

    with reported(Refused, NoCoordinator):
        return client.call(action, **kwargs)


def connects(timeout: float = 30.0) -> Callable[[Callable[..., None]], Callable[..., None]]:
    """Give a command the connection options (``--timeout`` defaulting to ``timeout``).

    The command declares ``connection: Connection`` instead of the five options; its own
    parameters come first in ``--help``, then the connection options.
    """
    options = [
        inspect.Parameter(
            name,
            inspect.Parameter.KEYWORD_ONLY,
            annotation=kind,
            default=timeout if name == "timeout" else None,
        )
        for name, kind in OPTIONS.items()
    ]

    def decorate(command: Callable[..., None]) -> Callable[..., None]:
        signature = inspect.signature(command, eval_str=True)
        own = [p for p in signature.parameters.values() if p.name != "connection"]

        def run(**values: Any) -> None:
            given = {field.name: values.pop(field.name) for field in fields(Connection)}
            command(connection=Connection(**given), **values)

        for attribute in ("__name__", "__doc__", "__module__"):  # typer's command name, help
            setattr(run, attribute, getattr(command, attribute))
        run.__signature__ = signature.replace(parameters=[*own, *options])  # type: ignore[attr-defined]
        return run

    return decorate
