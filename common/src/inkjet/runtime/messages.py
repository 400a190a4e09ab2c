"""Every message kind of the runtime in one table: its body, its arrays, its key, its path.

:data:`SPECS` is the single source the frame codec (:mod:`inkjet.runtime.wire`), the key
expressions (:mod:`inkjet.runtime.keys`) and the message tables of docs/protocol.md
(``docs/protocol_tables.py``) read, so adding a kind, a body field or an array is
one edit here.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

NAME_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$"
"""Job ids, worker ids, users and controllers: safe in key expressions and file names."""


class Kind(StrEnum):
    """What a message is; :data:`SPECS` says what each one carries and where it travels."""

    ASSIGN = "assign"
    READY = "ready"
    START = "start"
    GRADIENT = "gradient"
    SUMS = "sums"
    STEP = "step"
    FINAL = "final"
    REQUEST = "request"
    REPLY = "reply"
    PROGRESS = "progress"
    PLANT_PRINT = "plant_print"


class ArrayName(StrEnum):
    """The names of the arrays that kinds carry; a str, so ``arrays[ArrayName.SCAN]`` works."""

    SCAN = "scan"
    PRICES = "prices"
    VALUES = "values"
    SUMS = "sums"
    U0 = "u0"
    PATTERN = "pattern"
    HEIGHTS = "heights"


class Body(BaseModel):
    """A kind's body: unknown fields are rejected, values are immutable."""

    model_config = ConfigDict(extra="forbid", frozen=True)


class Empty(Body):
    """Body of kinds whose content is all in ids and arrays."""


class AssignBody(Body):
    epoch: int = Field(ge=0, description="bumped by every reassignment of the job")
    regions: list[int] = Field(description="regions this worker holds; empty releases the job")
    shares: list[list[int]] = Field(
        default_factory=list,
        max_length=100_000,
        description="the regions of every worker's share, to derive the exchange plan",
    )
    config: dict[str, Any] = Field(description="the JobConfig, model_dump(mode='json')")


class ReadyBody(Body):
    epoch: int = Field(ge=0, description="the assignment this share was built for")
    factors: tuple[float, float, float] = Field(description="Share.lipschitz_factors()")
    error: str = Field("", description="why the worker cannot build its share, if it cannot")


class StartBody(Body):
    epoch: int = Field(ge=0, description="the assignment this solve attempt runs under")


class StepBody(Body):
    gamma: float = Field(description="the step γ^s of the price update")
    stop: bool = Field(description="the solve is over: send `final` instead of the next prices")
    momentum: float = Field(
        0.0,
        description="`nesterov`: β of the next prices y = λ^{s+1} + β (λ^{s+1} − λ^s); else 0",
    )
    retry: bool = Field(
        False,
        description="`nonmonotone-bb`, `scaled-bb`: the prices just tried are refused; the "
        "next are the last accepted prices plus `gamma` times their direction",
    )


Action = Literal["submit", "jobs", "status", "result", "cancel", "workers", "preview"]


class RequestBody(Body):
    action: Action = Field(description="the API call; must equal the last segment of the key")
    job_id: str | None = Field(
        None,
        pattern=NAME_PATTERN,
        description="the job of status, result, cancel and preview; leave it out (or null) "
        'otherwise, never `""`. The header\'s `job` stays empty',
    )
    config: dict[str, Any] | None = Field(None, description="submit only: the job document")
    request_id: str | None = Field(
        None,
        pattern=NAME_PATTERN,
        description="submit only: an id the client chose for this submission; the same id "
        "asked again (after a timeout) answers with the first request's job, or its refusal, "
        "and makes no second job",
    )
    controller: str | None = Field(
        None,
        pattern=NAME_PATTERN,
        description="preview only: whose stored layer's maps to send (`ol`, `dmpc`); left out, "
        "the controller of the job's newest stored layer",
    )
    layer: int | None = Field(
        None,
        ge=0,
        description="preview only: which of that controller's stored layers (0 is the first); "
        "left out, its newest. A layer not stored is refused",
    )
    paths: list[str] | None = Field(
        None,
        max_length=10_000,
        description="result only: send just these files of the result (paths as its replies "
        "name them, e.g. `metrics.json`); left out, every file. A path not in the result is "
        "refused",
    )


class ReplyBody(Body):
    ok: bool = Field(description="false: refused, and `reason` says why")
    reason: str = Field("", description="why the request was refused")
    data: dict[str, Any] = Field(
        default_factory=dict, description="the answer (see the coordinator API)"
    )


JobStatus = Literal["admitting", "queued", "running", "done", "failed", "cancelled"]
TERMINAL: frozenset[str] = frozenset({"done", "failed", "cancelled"})
EXIT_CODES = {"done": 0, "failed": 1, "cancelled": 3}
"""Exit code of ``inkjet submit`` per final job status."""


class ProgressBody(Body):
    status: JobStatus = Field(description="the job's status now")
    layers_done: int = Field(ge=0, description="layers printed so far, all controllers")
    layers: int = Field(ge=0, description="layers in all, every controller's counted")
    iterations: int = Field(
        0, ge=0, description="iterations of the layer just printed; 0 on a change of status"
    )
    seconds: float = Field(0.0, description="planning time of the layer just printed")
    message: str = Field(
        "", description="what happened (`dmpc layer 2/3: …`), or why the job failed or stopped"
    )
    price_changes: list[float] = Field(
        default_factory=list,
        max_length=100_000,
        description="DMPC: ‖λ^{s+1} − λ^s‖ per iteration of the layer just printed; else empty",
    )


class PlantPrintBody(Body):
    config: dict[str, Any] = Field(description="the JobConfig, model_dump(mode='json')")
    controller: str = Field(pattern=NAME_PATTERN, description="which controller's print")


JOB_KEY = "job/{job}/{kind}"
"""Key shapes below ``{ns}/``; a shape with ``{job}`` is a job key, checked against headers."""
JOB_REGION_KEY = "job/{job}/{kind}/{region}"
LAYER_KEY = "job/{job}/layer/{layer}/{kind}"
LAYER_REGION_KEY = "job/{job}/layer/{layer}/{kind}/{region}"


@dataclass(frozen=True)
class KindSpec:
    """What one kind carries and where it travels."""

    body: type[Body]
    arrays: tuple[str, ...] | None
    """Exactly these names (in the order senders write them); None: any (replies)."""
    key: str | None
    """Its key below ``{ns}/``, ``{kind}`` being the kind; None: the answer to a query."""
    path: str
    """Who sends it to whom."""
    summary: str
    reply_arrays: tuple[str, ...] = ()
    """For a query: the arrays its reply carries."""


SPECS: dict[Kind, KindSpec] = {
    Kind.ASSIGN: KindSpec(
        AssignBody, (), "{kind}/{worker}", "coordinator → worker", "the regions it holds now"
    ),
    Kind.READY: KindSpec(ReadyBody, (), JOB_REGION_KEY, "worker → coordinator", "a share is built"),
    Kind.START: KindSpec(
        StartBody,
        (ArrayName.SCAN, ArrayName.PRICES),
        LAYER_REGION_KEY,
        "coordinator → workers",
        "a region's scan and warm-start λ for a solve attempt",
    ),
    Kind.GRADIENT: KindSpec(
        Empty,
        (ArrayName.VALUES,),
        LAYER_REGION_KEY,
        "worker → workers",
        "∇g_j^s on the nodes other shares' tiles hold, beside the sums",
    ),
    Kind.SUMS: KindSpec(
        Empty,
        (ArrayName.SUMS,),
        LAYER_REGION_KEY,
        "worker → coordinator (per share)",
        "a share's partial sums at iteration s",
    ),
    Kind.STEP: KindSpec(
        StepBody, (), LAYER_KEY, "coordinator → workers", "γ^s, how to move, whether to stop"
    ),
    Kind.FINAL: KindSpec(
        Empty,
        (ArrayName.U0, ArrayName.PRICES),
        LAYER_REGION_KEY,
        "worker → coordinator (per share)",
        "u₀ and final λ on the share's nodes",
    ),
    Kind.REQUEST: KindSpec(
        RequestBody,
        (),
        "coordinator/api/{user}/{action}",
        "client → coordinator (query)",
        "an API call; `result` replies carry files",
    ),
    Kind.REPLY: KindSpec(ReplyBody, None, None, "answerer → asker", "the answer to a query"),
    Kind.PROGRESS: KindSpec(
        ProgressBody, (), JOB_KEY, "coordinator → anyone", "a job's state changed"
    ),
    Kind.PLANT_PRINT: KindSpec(
        PlantPrintBody,
        (ArrayName.PATTERN, ArrayName.HEIGHTS),
        "plant/print",
        "coordinator → plant-sim (query)",
        "print one layer",
        reply_arrays=(ArrayName.HEIGHTS, ArrayName.SCAN),
    ),
}
