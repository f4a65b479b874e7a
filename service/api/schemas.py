"""Request and response bodies of the HTTP contract (SPEC section 3), separate from tensors.

Every request model forbids unknown fields and non-finite numbers and is strict about
types ("0.4" is not a number), so a malformed request fails here with a located error.
"""

from __future__ import annotations

from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field

from service.core.problem import Params

Identifier = Annotated[str, Field(min_length=1, max_length=128)]
Positive = Annotated[float, Field(gt=0)]
Gain = Annotated[float, Field(ge=0)]


class RequestModel(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, strict=True)


class UserIn(RequestModel):
    """A mobile user (device) with one task."""

    id: Identifier = Field(description="unique among the users")
    task_size: Positive = Field(description="the task's size d_i, in bits (any unit works if used consistently)")
    local_cpu: Positive | None = Field(
        None,
        description="the device's own CPU f_i^loc, in the unit of servers[].cpu (cycles/s); when given, part "
        "or all of the task may run on the device. A user with no usable link and no local_cpu is unserved.",
    )


class ServerIn(RequestModel):
    """An edge server with its own band and CPU."""

    id: Identifier = Field(description="unique among the servers")
    cpu: Positive = Field(description="the server's CPU capacity f_j, in cycles/s, shared by its users")


class LinkIn(RequestModel):
    """One user-server link of the sparse form; an absent pair has no link."""

    user: Identifier = Field(description="a users[].id")
    server: Identifier = Field(description="a servers[].id")
    gain: Gain = Field(description="the channel power gain h_ij (linear, not dB); 0 means no link")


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
    """The cell's physical constants (docs/MODEL.md); every one defaults to the paper's value."""

    bandwidth: Positive = Field(_DEFAULTS.bandwidth, description="b, each server's own band, in Hz")
    noise_power: Positive = Field(
        _DEFAULTS.noise_power, description="sigma^2, the noise power over one server's whole band, in W"
    )
    cycles_per_bit: Positive = Field(_DEFAULTS.cycles_per_bit, description="c, CPU cycles per task bit")
    p_max: Positive = Field(_DEFAULTS.p_max, description="each user's transmit power budget over all its links, in W")


EXAMPLE_CELL = {
    "users": [{"id": "u1", "task_size": 0.42}, {"id": "u2", "task_size": 0.7, "local_cpu": 0.2}],
    "servers": [{"id": "s1", "cpu": 0.8}, {"id": "s2", "cpu": 0.5}],
    "channel_gains": [[0.31, 0.05], [0.12, 0.6]],
}


class AllocateRequest(RequestModel):
    """One cell. Give exactly one of ``channel_gains`` (dense N×M) and ``links`` (sparse)."""

    users: list[UserIn] = Field(min_length=1, description="the users; their order is the rows of channel_gains")
    servers: list[ServerIn] = Field(
        min_length=1, description="the servers; their order is the columns of channel_gains"
    )
    channel_gains: list[list[Gain]] | None = Field(
        None, description="dense N×M gains h_ij (linear), rows in users order, columns in servers order; 0 = no link"
    )
    links: list[LinkIn] | None = Field(None, description="sparse links; an absent pair has no link")
    params: ParamsIn | None = Field(None, description="physical constants; the paper's defaults when omitted")
    solver: str = Field("lognn", description="lognn, lognn-refine, local-search, ga or equal-split")
    model_version: Identifier | None = Field(
        None,
        description="pin the model version that answers (404 model_version_not_found when the store has "
        "no good version of that name); default: the active one",
    )
    time_budget_ms: Annotated[float, Field(gt=0, le=600_000)] | None = Field(
        None, description="cap on an iterative solver's time (local-search, lognn-refine, ga), in ms"
    )
    warm_start: list[WarmStartIn] | None = Field(
        None, description="the previous slot's association; iterative solvers start from it and never end worse"
    )

    model_config = ConfigDict(json_schema_extra={"examples": [EXAMPLE_CELL]})


class AllocationOut(BaseModel):
    """One link (or a local share) with a nonzero decision; omitted links are all 0."""

    user: str = Field(description="users[].id")
    server: str | None = Field(description="servers[].id, or null for the share computed on the device")
    offload: float = Field(description="x_ij, the share of the task sent on this link (or computed locally)")
    power: float = Field(description="p_ij, transmit power on this link, in W (0 for a local share)")
    cpu: float = Field(
        description="f_ij, the CPU the server gives this share, in cycles/s (local_cpu for a local share)"
    )


class UserDelayOut(BaseModel):
    id: str = Field(description="users[].id")
    delay: float = Field(description="D_i = transmission + computing, in seconds (task units / rate units)")
    transmission_delay: float = Field(description="sum_j d_i x_ij / r_ij")
    computing_delay: float = Field(description="sum_j c d_i x_ij / f_ij, plus c d_i x_i0 / f_i^loc")


class DelaySummary(BaseModel):
    mean: float = Field(description="mean over served users of D_i (the paper's figure)")
    total: float = Field(description="sum over served users of D_i")
    max: float = Field(description="the worst served user's D_i")
    served: int = Field(description="the number of users the figures cover (all users but the unserved)")


class AllocateResponse(BaseModel):
    model_version: str | None = Field(description="the model that served the request; null when none is loaded")
    solver: str = Field(description="the solver that produced the answer (local-search while no model is ready)")
    pipeline: str | None = Field(
        None, description="for lognn: which candidate won on the exact objective, 'network' or 'best-snr floor'"
    )
    allocations: list[AllocationOut]
    users: list[UserDelayOut] = Field(description="every served user's delay")
    unserved: list[str] = Field(description="users with no usable link and no local CPU: no allocation, no delay")
    predicted_delay: DelaySummary = Field(description="the objective evaluated on exactly the returned numbers")
    inference_ms: float = Field(description="the solver's wall time inside the server, in ms")


class BatchRequest(RequestModel):
    """Several cells in one request; each is answered on its own."""

    cells: list[AllocateRequest] = Field(min_length=1, description="allocate bodies")


class FinetuneRequest(RequestModel):
    scenarios: list[AllocateRequest] = Field(default_factory=list)
    use_recent_traffic: bool = True
    steps: int = Field(200, ge=1)
    learning_rate: Positive = 1e-4
    # Bounded to what torch's generators and an int64 take.
    seed: int = Field(0, ge=0, le=2**63 - 1)


class FinetuneAccepted(BaseModel):
    job_id: str
    status_url: str


class ModelOut(BaseModel):
    version: str
    active: bool = Field(description="the store's active pointer names this version")
    serving: bool = Field(description="this service answers /allocate with this version")
    good: bool = Field(
        description="it loads: its manifest is readable, its weights match their sha256, load without "
        "unpickling, are finite and rebuild the manifest's architecture"
    )
    error: str | None = None
    parent: str | None = None
    lineage: list[str]
    created_at: str | None = None
    metrics: dict = Field(default_factory=dict)
    training_data: dict = Field(default_factory=dict)
    config: dict = Field(default_factory=dict)
    sha256: str | None = None


class ModelsOut(BaseModel):
    active: str | None
    serving: str | None
    versions: list[ModelOut]


class HealthOut(BaseModel):
    status: str
    model_version: str | None = None
    detail: str | None = None


class ErrorDetail(BaseModel):
    field: str | None = None
    message: str


class ErrorBody(BaseModel):
    code: str
    message: str
    details: list[ErrorDetail] = Field(default_factory=list)


class ErrorResponse(BaseModel):
    error: ErrorBody


class BatchResponse(BaseModel):
    results: list[AllocateResponse | ErrorResponse] = Field(
        description="one item per cell, in order: an allocate answer, or {'error': {...}} for that cell alone"
    )
