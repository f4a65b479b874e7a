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
    id: Identifier
    task_size: Positive


class ServerIn(RequestModel):
    id: Identifier
    cpu: Positive


class LinkIn(RequestModel):
    user: Identifier
    server: Identifier
    gain: Gain


# The physical defaults are the core's (the paper's), defined once in service.core.problem.Params.
_DEFAULTS = Params()


class ParamsIn(RequestModel):
    bandwidth: Positive = _DEFAULTS.bandwidth
    noise_power: Positive = _DEFAULTS.noise_power
    cycles_per_bit: Positive = _DEFAULTS.cycles_per_bit
    p_max: Positive = _DEFAULTS.p_max


class AllocateRequest(RequestModel):
    """One cell. Give exactly one of ``channel_gains`` (dense N×M) and ``links`` (sparse)."""

    users: list[UserIn] = Field(min_length=1)
    servers: list[ServerIn] = Field(min_length=1)
    channel_gains: list[list[Gain]] | None = None
    links: list[LinkIn] | None = None
    params: ParamsIn | None = None
    solver: str = "lognn"

    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "users": [{"id": "u1", "task_size": 0.42}, {"id": "u2", "task_size": 0.7}],
                    "servers": [{"id": "s1", "cpu": 0.8}],
                    "channel_gains": [[0.31], [0.12]],
                    "params": {"bandwidth": 1.0, "noise_power": 1e-9, "cycles_per_bit": 1.0, "p_max": 1.0},
                    "solver": "lognn",
                }
            ]
        }
    )


class AllocationOut(BaseModel):
    user: str
    server: str
    offload: float
    power: float
    cpu: float


class UserDelayOut(BaseModel):
    id: str
    delay: float
    transmission_delay: float
    computing_delay: float


class DelaySummary(BaseModel):
    mean: float
    total: float
    max: float


class AllocateResponse(BaseModel):
    model_version: str | None = Field(description="the model that served the request; null when none is loaded")
    solver: str = Field(description="the solver that produced the answer (local-search while no model is ready)")
    allocations: list[AllocationOut]
    users: list[UserDelayOut]
    predicted_delay: DelaySummary
    inference_ms: float


class FinetuneRequest(RequestModel):
    scenarios: list[AllocateRequest] = Field(default_factory=list)
    use_recent_traffic: bool = True
    steps: int = Field(200, ge=1)
    learning_rate: Positive = 1e-4
    seed: int = 0


class FinetuneAccepted(BaseModel):
    job_id: str
    status_url: str


class ModelOut(BaseModel):
    version: str
    active: bool = Field(description="the store's active pointer names this version")
    serving: bool = Field(description="this service answers /allocate with this version")
    good: bool = Field(description="its manifest is readable and its weights match their sha256")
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
