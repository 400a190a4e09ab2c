"""The coordinator's client of the plant-sim: one blocking query per layer.

The request carries the droplet pattern and the true heights the layer is printed on, so
the plant-sim is stateless and a repeated request prints exactly the same layer again.
A plant bridged to a real printer may answer that the layer still waits for its scan
(``data["waiting"]`` says for which file and why); the client hands that on and asks again.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import zenoh
from inkjet.runtime.keys import Keys
from inkjet.runtime.messages import ArrayName, Kind, PlantPrintBody, ReplyBody
from inkjet.runtime.wire import DEFAULT_LIMITS, Limits, Message, ProtocolError, decode, encode

log = logging.getLogger("inkjet.coordinator.plant")


class PlantError(RuntimeError):
    """The plant-sim refused a print request; the reason is the message."""


class PlantClient:
    """The coordinator's side: one blocking query per layer, retried until a plant answers."""

    def __init__(
        self, session: zenoh.Session, keys: Keys, timeout: float, limits: Limits = DEFAULT_LIMITS
    ) -> None:
        self.session, self.keys, self.timeout, self.limits = session, keys, timeout, limits
        self._token = zenoh.CancellationToken()

    def cancel(self) -> None:
        """Interrupt the query in flight (shutdown or job cancel)."""
        self._token.cancel()

    def print_layer(
        self,
        job: str,
        config: dict[str, Any],
        controller: str,
        layer: int,
        pattern: np.ndarray,
        heights: np.ndarray,
        aborted: Callable[[], bool],
        on_wait: Callable[[str], None] = lambda status: None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """(true heights, scan) after printing ``pattern`` on ``heights``; while a bridged
        printer's scan is awaited, ``on_wait`` gets what the layer waits for."""
        frame = encode(
            Message(
                Kind.PLANT_PRINT,
                job=job,
                layer=layer,
                sender="coordinator",
                body=PlantPrintBody(config=config, controller=controller),
                arrays={ArrayName.PATTERN: pattern, ArrayName.HEIGHTS: heights},
            )
        )
        while not aborted():
            if self._token.is_cancelled:
                self._token = zenoh.CancellationToken()
            replies = self.session.get(
                self.keys.plant_print,
                payload=frame,
                timeout=self.timeout,
                cancellation_token=self._token,
            )
            waiting = None
            for reply in replies:
                if reply.ok is None:
                    log.warning("plant-sim error reply: %s", reply.err)
                    continue
                try:
                    answer = decode(reply.ok.payload.to_bytes(), self.limits)
                except ProtocolError as err:
                    log.warning("dropped a plant reply: %s", err)
                    continue
                body = answer.body
                if answer.kind is not Kind.REPLY or not isinstance(body, ReplyBody):
                    log.warning("dropped a plant reply of kind %s", answer.kind)
                    continue
                if not body.ok:
                    raise PlantError(body.reason)
                if "waiting" not in body.data:
                    return answer.arrays[ArrayName.HEIGHTS], answer.arrays[ArrayName.SCAN]
                waiting = str(body.data["waiting"])
                break
            if waiting is not None:
                on_wait(waiting)
            elif not aborted():
                log.warning(
                    "no plant-sim answered on %s for job %s layer %d; retrying in 1 s",
                    self.keys.plant_print,
                    job,
                    layer,
                )
                time.sleep(1.0)
        raise InterruptedError(f"job {job}: printing layer {layer} interrupted")
