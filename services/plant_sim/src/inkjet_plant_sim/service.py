"""The plant simulator service: prints and scans one layer per query.

One query per layer: the coordinator sends the droplet pattern and the true heights the
layer is printed on; the plant-sim prints (seeded printer draws), scans and replies with
the new true heights and the scan. Carrying the heights makes the simulator stateless, so
a repeated request (after a coordinator restart) prints exactly the same layer again, and
the plant-sim itself can be restarted at any time.

A job with ``plant.kind: bridge`` is printed by a real printer instead
(:mod:`inkjet.plant.bridge`): the query sends the layer to its outbox and waits up to
``PATIENCE`` seconds for the scan; without one the reply says what the layer waits for and
the coordinator asks again. The bridge keeps its state in its folder, so the plant-sim stays
restartable, and a cancelled job simply stops being asked for.
"""

from __future__ import annotations

import json
import logging
import queue
import threading
from collections import OrderedDict
from typing import Any, ClassVar

import zenoh
from inkjet.config import ConfigError, parse_job
from inkjet.plant.bridge import BridgePlant, Waiting, make_plant
from inkjet.plant.emulated import Plant
from inkjet.runtime.keys import Keys
from inkjet.runtime.messages import ArrayName, Kind, PlantPrintBody, ReplyBody
from inkjet.runtime.session import SessionSettings, close, open_session
from inkjet.runtime.wire import DEFAULT_LIMITS, Limits, Message, ProtocolError, decode, encode
from pydantic import Field

log = logging.getLogger("inkjet.plant")
PLANT = "plant-sim"
PATIENCE = 2.0
"""Seconds a bridged layer's query waits for the scan before replying that it still waits."""


class PlantSettings(SessionSettings):
    """Plant simulator settings (flags or INKJET_* variables)."""

    certificate_role: ClassVar[str] = "plant-sim"

    cached_jobs: int = Field(
        2,
        ge=1,
        le=100,
        description="Plants (printer + scanner models, or printer bridges) kept built, one per "
        "job and controller",
    )


class PlantSim:
    """Answers print queries one at a time, in its own thread, never in a Zenoh callback."""

    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        cached_jobs: int = 2,
        limits: Limits = DEFAULT_LIMITS,
    ) -> None:
        self.session, self.keys, self.limits = session, keys, limits
        self.cached_jobs = cached_jobs
        self.plants: OrderedDict[tuple[str, str, str], Plant | BridgePlant] = OrderedDict()
        self.queries: queue.Queue[zenoh.Query] = queue.Queue()

    def run(self, stop: threading.Event) -> None:
        queryable = self.session.declare_queryable(self.keys.plant_print, self.queries.put)
        token = self.session.liveliness().declare_token(self.keys.plant_alive)
        log.info("plant-sim ready on %s", self.keys.plant_print)
        try:
            while not stop.is_set():
                try:
                    query = self.queries.get(timeout=0.2)
                except queue.Empty:
                    continue
                reply = self.answer(query.payload.to_bytes() if query.payload else b"")
                query.reply(str(query.key_expr), encode(reply))
                query.drop()
        finally:
            token.undeclare()
            queryable.undeclare()

    def answer(self, frame: bytes) -> Message:
        """Print one layer, or say why not."""
        try:
            request = decode(frame, self.limits)
            if request.kind is not Kind.PLANT_PRINT:
                raise ProtocolError(f"{request.kind} sent to the plant")
            body = request.body
            assert isinstance(body, PlantPrintBody)
            plant = self._plant(request.job, body.config, body.controller)
            n = plant.heights.size
            pattern, heights = request.arrays[ArrayName.PATTERN], request.arrays[ArrayName.HEIGHTS]
            if pattern.shape != (n,) or heights.shape != (n,):
                raise ProtocolError(
                    f"pattern and heights must have shape ({n},), got "
                    f"{pattern.shape} and {heights.shape}"
                )
            plant.heights = heights.astype(float)
            scan = plant.print_layer(pattern, request.layer, PATIENCE)
        except Waiting as waiting:
            return Message(
                Kind.REPLY,
                job=request.job,
                layer=request.layer,
                sender=PLANT,
                body=ReplyBody(ok=True, data={"waiting": str(waiting)}),
            )
        except (
            ProtocolError,
            ConfigError,
            ValueError,
            OSError,
        ) as err:  # OSError: the bridge folder
            log.warning("refused a print request: %s", err)
            return Message(Kind.REPLY, sender=PLANT, body=ReplyBody(ok=False, reason=str(err)))
        log.info(
            "job %s %s layer %d printed and scanned", request.job, body.controller, request.layer
        )
        return Message(
            Kind.REPLY,
            job=request.job,
            layer=request.layer,
            sender=PLANT,
            body=ReplyBody(ok=True),
            arrays={ArrayName.HEIGHTS: plant.heights, ArrayName.SCAN: scan},
        )

    def _plant(self, job: str, config: dict[str, Any], controller: str) -> Plant | BridgePlant:
        key = (job, controller, json.dumps(config, sort_keys=True))
        if key not in self.plants:
            log.info("building the plant of job %s %s", job, controller)
            self.plants[key] = make_plant(parse_job(config), f"{job}_{controller}")
            while len(self.plants) > self.cached_jobs:
                self.plants.popitem(last=False)
        self.plants.move_to_end(key)
        return self.plants[key]


def serve(settings: PlantSettings, stop: threading.Event) -> None:
    session = open_session(settings, PLANT)
    try:
        PlantSim(session, settings.keys, settings.cached_jobs, settings.limits).run(stop)
    finally:
        close(session, PLANT)
