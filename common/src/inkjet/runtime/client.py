"""The client side of the coordinator API, for the command line and the tests."""

from __future__ import annotations

from typing import Any

import numpy as np
import zenoh

from inkjet.runtime.keys import DEFAULT_USER, Keys
from inkjet.runtime.messages import Action, Kind, ReplyBody, RequestBody
from inkjet.runtime.wire import DEFAULT_LIMITS, Limits, Message, ProtocolError, decode, encode


class NoCoordinator(ConnectionError):
    """Nothing answered on the coordinator's API key."""


class Refused(RuntimeError):
    """The coordinator answered, but declined; the message is its reason."""


class Client:
    """Blocking API calls: one query, its replies (one, or one per file of a result)."""

    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        timeout: float = 30.0,
        limits: Limits = DEFAULT_LIMITS,
        user: str = DEFAULT_USER,
    ) -> None:
        """``user``: the common name of the session's client certificate."""
        self.session, self.keys, self.timeout, self.limits = session, keys, timeout, limits
        self.user = user

    def coordinator_alive(self) -> bool:
        replies = self.session.liveliness().get(self.keys.coordinator_alive, timeout=5.0)
        return any(reply.ok is not None for reply in replies)

    def call(
        self,
        action: Action,
        job_id: str | None = None,
        config: dict[str, Any] | None = None,
        request_id: str | None = None,
        **fields: Any,
    ) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        """(data, arrays) of a successful reply; :class:`Refused` with the reason otherwise.

        ``request_id`` (submit): the same id asked again answers with the first request's
        job. ``fields``: the request body's others (a preview's ``controller`` and
        ``layer``, a result's ``paths``).
        """
        body = RequestBody(
            action=action, job_id=job_id, config=config, request_id=request_id, **fields
        )
        return self.ask(body)

    def ask(
        self, body: RequestBody, user: str | None = None, sender: str = "cli"
    ) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        """One query of ``body`` under ``user``'s name (default: the session's) and its
        replies: one, or one per file of a result."""
        request = Message(Kind.REQUEST, sender=sender, body=body)
        key = self.keys.coordinator_api(user or self.user, body.action)
        data: dict[str, Any] | None = None
        arrays: dict[str, np.ndarray] = {}
        replies = self.session.get(
            key,
            payload=encode(request),
            timeout=self.timeout,
            consolidation=zenoh.ConsolidationMode.NONE,  # keep every reply of a result
        )
        for reply in replies:
            if reply.ok is None:
                continue
            try:
                answer = decode(reply.ok.payload.to_bytes(), self.limits)
            except ProtocolError as err:
                raise NoCoordinator(f"unreadable reply on {key}: {err}") from None
            answered = answer.body
            if answer.kind is not Kind.REPLY or not isinstance(answered, ReplyBody):
                raise NoCoordinator(f"a {answer.kind} message answered on {key}")
            if not answered.ok:
                raise Refused(answered.reason)
            data = answered.data if data is None else data
            arrays.update(answer.arrays)  # a result comes as one reply per file
        if data is None:
            raise NoCoordinator(f"no coordinator answered on {key} within {self.timeout:g} s")
        if "files" in data and len(arrays) != data["files"]:
            raise NoCoordinator(
                f"{len(arrays)} of the {data['files']} files of the result arrived within "
                f"{self.timeout:g} s"
            )
        return data, arrays
