"""Request and response bodies of the HTTP contract (docs/API.md), separate from tensors.

Every request model forbids unknown fields and non-finite numbers and is strict about
types ("0.4" is not a number), so a malformed request fails here with a located error.
Every field carries a description with its unit, which /openapi.json and /docs show; the
model behind the units is docs/API.md, "The model". Optional request fields have no ``null``
in the JSON schema (see :func:`optional`): omit a field to get its default.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field
from typing_extensions import TypedDict

from service.core.params import Params
from service.core.recipe import DEFAULT_RECIPE
from service.jobs.records import JobRecord

# Every error code the service answers with (docs/API.md, "Errors"); an ApiError takes no other.
ErrorCode = Literal[
    "bad_request",
    "unauthorized",
    "forbidden",
    "not_found",
    "model_version_not_found",
    "method_not_allowed",
    "conflict",
    "version_corrupt",
    "payload_too_large",
    "unsupported_media_type",
    "invalid_input",
    "numerically_out_of_range",
    "unanswerable",
    "overloaded",
    "not_ready",
    "store_unwritable",
    "no_writer",
    "internal_error",
]

Identifier = Annotated[str, Field(min_length=1, max_length=128)]
Positive = Annotated[float, Field(gt=0)]
Gain = Annotated[float, Field(ge=0)]


def _not_null(schema: dict[str, Any]) -> None:
    """``anyOf: [X, null]`` with default null → X: the schema says "omit it", not "send null"."""
    schema.pop("default", None)
    branches = [branch for branch in schema.pop("anyOf", []) if branch != {"type": "null"}]
    if len(branches) == 1:
        schema.update(branches[0])
    elif branches:
        schema["anyOf"] = branches


def optional(description: str) -> Any:
    """An optional request field: absent means its documented default (the service accepts null too)."""
    return Field(None, description=description, json_schema_extra=_not_null)


class RequestModel(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, strict=True)


class UserIn(RequestModel):
    """A mobile user (device) with one task."""

    id: Identifier = Field(description="unique among the users")
    task_size: Positive = Field(description="d_i, the task's size in bits (or any unit used consistently)")
    local_cpu: Positive | None = optional(
        "f_i^loc, the device's own CPU in cycles/s (the unit of servers[].cpu); when given, part or all of "
        "the task may run on the device. A user with no positive-gain link and no local_cpu is unserved."
    )


class ServerIn(RequestModel):
    """An edge server with its own band and CPU."""

    id: Identifier = Field(description="unique among the servers")
    cpu: Positive = Field(description="f_j, the server's CPU capacity in cycles/s, shared by the users it serves")


# A TypedDict rather than a model: a large cell lists 10^4-10^5 links, and validating them into
# plain dicts is about 5x faster than building a model instance per link (docs/BENCHMARKS.md).
class LinkIn(TypedDict):
    """One user-server link of the sparse form; an absent pair has no link."""

    __pydantic_config__ = ConfigDict(extra="forbid", allow_inf_nan=False, strict=True)  # type: ignore[misc]

    user: Annotated[Identifier, Field(description="a users[].id")]
    server: Annotated[Identifier, Field(description="a servers[].id")]
    gain: Annotated[
        Gain, Field(description="h_ij, the channel power gain (linear and dimensionless, not dB); 0 means no link")
    ]


class WarmStartIn(RequestModel):
    """One user's association in the previous slot."""

    user: Identifier = Field(description="a users[].id (unknown ids are ignored)")
    server: Identifier | None = Field(
        description="the servers[].id it sent its task to, or null when it computed locally (unknown or "
        "unlinked servers are ignored)"
    )


# The physical defaults are the core's (the paper's), defined once in service.core.problem.Params.
_DEFAULTS = Params()


class ParamsIn(RequestModel):
    """The cell's physical constants (docs/API.md, "The model"); each defaults to the paper's value."""

    bandwidth: Positive = Field(
        _DEFAULTS.bandwidth, description="b, the width of each server's own band in Hz (every server has one)"
    )
    noise_power: Positive = Field(
        _DEFAULTS.noise_power, description="sigma^2, the noise power over one server's whole band, in W"
    )
    cycles_per_bit: Positive = Field(_DEFAULTS.cycles_per_bit, description="c, the CPU cycles one task bit needs")
    p_max: Positive = Field(
        _DEFAULTS.p_max, description="each user's transmit power budget in W, summed over all its links"
    )


EXAMPLE_CELL = {
    "users": [{"id": "u1", "task_size": 0.42}, {"id": "u2", "task_size": 0.7, "local_cpu": 0.2}],
    "servers": [{"id": "s1", "cpu": 0.8}, {"id": "s2", "cpu": 0.5}],
    "channel_gains": [[0.31, 0.05], [0.12, 0.6]],
}


def _examples(schema: dict[str, Any]) -> None:
    schema["examples"] = [EXAMPLE_CELL]


class AllocateRequest(RequestModel):
    """One cell. Give exactly one of ``channel_gains`` (dense N×M) and ``links`` (sparse)."""

    # /openapi.json splits this schema into DenseCell and SparseCell (one of them), see
    # service.api.app.split_link_forms: generators then build a type for each form.
    model_config = ConfigDict(json_schema_extra=_examples)

    users: list[UserIn] = Field(min_length=1, description="the users; their order is the rows of channel_gains")
    servers: list[ServerIn] = Field(
        min_length=1, description="the servers; their order is the columns of channel_gains"
    )
    channel_gains: list[list[Gain]] | None = optional(
        "the dense form: N×M channel power gains h_ij (linear), rows in users order, columns in servers "
        "order; 0 means no link"
    )
    links: list[LinkIn] | None = optional(
        "the sparse form: the links that exist, each pair at most once; an absent pair has no link"
    )
    params: ParamsIn | None = optional("the physical constants; the paper's defaults when omitted")
    solver: str = Field(
        "lognn", description="lognn (default), lognn-refine, local-search, ga or equal-split (docs/SOLVERS.md)"
    )
    model_version: Identifier | None = optional(
        "pin the model version that answers (404 model_version_not_found when the store has no good version "
        "of that name); default: the serving one"
    )
    time_budget_ms: Annotated[float, Field(gt=0, le=600_000)] | None = optional(
        "cap on an iterative solver's wall time (local-search, lognn-refine, ga), in ms; ignored by the others"
    )
    warm_start: list[WarmStartIn] | None = optional(
        "the previous slot's association; iterative solvers start from it and never end worse than it"
    )


class AllocationOut(BaseModel):
    """One link (or a local share) with a nonzero decision; omitted links are all 0."""

    user: str = Field(description="users[].id")
    server: str | None = Field(description="servers[].id, or null for the share computed on the device")
    offload: float = Field(description="x_ij, the share of the task sent on this link (or computed locally), in [0, 1]")
    power: float = Field(description="p_ij, the transmit power on this link in W (0 for a local share)")
    cpu: float = Field(
        description="f_ij, the CPU in cycles/s that the server gives this share (the device's local_cpu for a "
        "local share)"
    )


class UserDelayOut(BaseModel):
    """One served user's delay and its two parts."""

    id: str = Field(description="users[].id")
    delay: float = Field(description="D_i = transmission_delay + computing_delay, in s")
    transmission_delay: float = Field(description="sum over links of d_i x_ij / r_ij, in s")
    computing_delay: float = Field(description="sum over links of c d_i x_ij / f_ij, plus c d_i x_i0 / f_i^loc, in s")


class DelaySummary(BaseModel):
    """The objective over the served users."""

    mean: float = Field(description="the mean over served users of D_i, in s (the paper's figure)")
    total: float = Field(description="the sum over served users of D_i, in s")
    max: float = Field(description="the largest D_i of a served user, in s")
    served: int = Field(description="the number of users the figures cover (every user but the unserved)")


class AllocateResponse(BaseModel):
    """A feasible allocation of one cell and the delay it gives."""

    model_version: str | None = Field(description="the model version that answered; null when none is loaded")
    solver: str = Field(description="the solver that produced the answer (local-search while no model is ready)")
    pipeline: str | None = Field(
        None,
        description="for lognn: the candidate that won on the exact objective, 'network' or 'best-snr floor'; "
        "null for the other solvers",
    )
    allocations: list[AllocationOut] = Field(description="every link or local share with a nonzero decision")
    users: list[UserDelayOut] = Field(description="every served user's delay, in users order")
    unserved: list[str] = Field(
        description="the users with no positive-gain link and no local_cpu: no allocation row, no delay"
    )
    predicted_delay: DelaySummary = Field(description="the objective evaluated on exactly the returned numbers")
    inference_ms: float = Field(description="the solver's wall time inside the server, in ms")


class BatchRequest(RequestModel):
    """Several cells in one request; each is answered on its own."""

    cells: list[AllocateRequest] = Field(
        min_length=1, description="allocate bodies; the size limits apply to all of them together"
    )


class FinetuneRequest(RequestModel):
    """A fine-tune job; every field is optional."""

    scenarios: list[AllocateRequest] = Field(
        default_factory=list, description="allocate bodies to train and validate on (their solver is ignored)"
    )
    use_recent_traffic: bool = Field(
        True, description="also use the last LOGNN_RECENT_TRAFFIC cells that /allocate answered"
    )
    steps: int = Field(DEFAULT_RECIPE.steps, ge=1, description="optimiser steps (at most LOGNN_FINETUNE_MAX_STEPS)")
    learning_rate: Positive = Field(DEFAULT_RECIPE.learning_rate, description="Adam's learning rate")
    # Bounded to what torch's generators and an int64 take.
    seed: int = Field(0, ge=0, le=2**63 - 1, description="seed of the held-out split and of training")


class FinetuneAccepted(BaseModel):
    """A job was queued."""

    job_id: str = Field(description="the job's id")
    status_url: str = Field(description="where GET and DELETE reach the job: /finetune/{job_id}")


class ModelOut(BaseModel):
    """One version of the model store."""

    model_config = ConfigDict(protected_namespaces=())

    version: str = Field(description="the version id")
    active: bool = Field(description="the store's active pointer names this version")
    serving: bool = Field(description="this service answers /allocate with this version")
    good: bool = Field(
        description="it loads: its manifest is readable, its weights match their sha256, load without "
        "unpickling, are finite and rebuild the manifest's architecture"
    )
    error: str | None = Field(None, description="why the store refuses this version; null when good")
    parent: str | None = Field(None, description="the version it was fine-tuned from; null for a trained one")
    lineage: list[str] = Field(description="this version, then its parent, its parent's parent, ...")
    created_at: str | None = Field(None, description="when it was published, ISO 8601 UTC")
    metrics: dict = Field(
        default_factory=dict,
        description="its figures: a fine-tuned version has metrics.gate, the publish gate's held-out and "
        "per-family reference-set mean delays (s) of the candidate and of its parent",
    )
    training_data: dict = Field(default_factory=dict, description="a summary of what it was trained on")
    config: dict = Field(default_factory=dict, description="the network's architecture")
    sha256: str | None = Field(None, description="sha256 of its weights file")


class ModelsOut(BaseModel):
    """Every version in the store."""

    active: str | None = Field(description="the version the store's active pointer names")
    serving: str | None = Field(
        description="the version answering /allocate (differs from active only when that one is corrupt)"
    )
    versions: list[ModelOut] = Field(description="every version, oldest first")


class LivenessOut(BaseModel):
    """The process answers."""

    status: str = Field(description="always 'ok'")


class ReadinessOut(BaseModel):
    """The model is loaded and warmed up."""

    model_config = ConfigDict(protected_namespaces=())

    status: str = Field(description="always 'ready' (a service that is not ready answers 503)")
    model_version: str | None = Field(description="the version answering /allocate")


class ErrorDetail(BaseModel):
    """One problem with a field of the request."""

    field: str = Field(description="the request field at fault, e.g. users[2].task_size")
    message: str = Field(description="what is wrong with it")


class ErrorBody(BaseModel):
    """What went wrong."""

    code: ErrorCode = Field(description="machine-readable; docs/API.md, 'Errors', says when each one is answered")
    message: str = Field(description="for people; repeats the first detail")
    details: list[ErrorDetail] = Field(default_factory=list, description="every problem found")


class ErrorResponse(BaseModel):
    """Every error answer has this body."""

    error: ErrorBody = Field(description="the error")


class BatchResponse(BaseModel):
    """One answer per cell."""

    results: list[AllocateResponse | ErrorResponse] = Field(
        description="one item per cell, in order: an allocate answer, or {'error': {...}} for that cell alone"
    )


class RecentCell(BaseModel):
    """A cell /allocate answered, as a sparse allocate body: send it back to /allocate to see a
    decision. Its ids are made up (u0, u1, ... and s0, s1, ...), and its unserved users are gone."""

    users: list[UserIn] = Field(description="the served users")
    servers: list[ServerIn] = Field(description="the servers")
    links: list[LinkIn] = Field(description="every link with a positive gain")
    params: ParamsIn = Field(description="the cell's physical constants")


class RecentTraffic(BaseModel):
    """The newest cells /allocate answered, newest first."""

    cells: list[RecentCell] = Field(description="up to `limit` cells, newest first")
    left_out: int = Field(description="cells among the newest `limit` left out for having more than `max_links` links")


class JobsOut(BaseModel):
    """The newest fine-tune jobs."""

    jobs: list[JobRecord] = Field(description="up to `limit` jobs, newest first")
