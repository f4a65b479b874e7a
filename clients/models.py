"""Typed request and response bodies of the HTTP contract (docs/API.md).

Request models forbid unknown fields, as the service does, so a typo fails on the caller's
side, as :class:`~clients.errors.InvalidRequest` (not pydantic's own error). Response models
ignore fields they do not know, so a newer service that adds a field does not break an older
client.
"""

from __future__ import annotations

from typing import Any, Self

import pydantic
from pydantic import BaseModel, ConfigDict, Field, model_validator

from clients.errors import InvalidRequest
from clients.health import Health as Health  # re-exported, its home before clients.health
from clients.health import _Response

JOB_ACTIVE_STATUSES = frozenset({"queued", "running"})
JOB_STATUSES = JOB_ACTIVE_STATUSES | {"succeeded", "rejected", "failed", "cancelled"}


# Wordings of pydantic's error types that read better after a field name.
_PROBLEMS = {"extra_forbidden": "is not a known field", "missing": "is required"}


def field_path(location: tuple[int | str, ...]) -> str | None:
    """``("users", 2, "task_size")`` → ``users[2].task_size``; None for the whole body."""
    path = ""
    for part in location:
        path += f"[{part}]" if isinstance(part, int) else (f".{part}" if path else part)
    return path or None


def refusal(error: pydantic.ValidationError) -> InvalidRequest:
    """pydantic's error as the :class:`InvalidRequest` the service would have answered."""
    problems: list[tuple[str | None, str]] = []
    for item in error.errors():
        field = field_path(item["loc"])
        problem = _PROBLEMS.get(item["type"]) or item["msg"].removeprefix("Value error, ").replace(
            "Input should be", "must be"
        )
        problems.append((field, f"{field} {problem}" if field else problem))
    return InvalidRequest.before_sending(problems)


class _Request(BaseModel):
    """A request body, checked where it is built: every failure is an :class:`InvalidRequest`."""

    # Schemas are built on first use: a command that validates one model builds only that one.
    model_config = ConfigDict(extra="forbid", defer_build=True)

    def __init__(self, /, **data: Any) -> None:
        try:
            super().__init__(**data)
        except pydantic.ValidationError as error:
            raise refusal(error) from error

    # Marks this __init__ as pydantic's own, so that pydantic validates nested requests (a
    # batch's cells, a cell's users and links) in its core as before, without calling it once
    # per item: the outermost request reports every problem with its full path.
    __init__.__pydantic_base_init__ = True  # type: ignore[attr-defined]

    @classmethod
    def model_validate(cls, obj: Any, **options: Any) -> Self:
        try:
            return super().model_validate(obj, **options)
        except pydantic.ValidationError as error:
            raise refusal(error) from error

    @classmethod
    def model_validate_json(cls, json_data: str | bytes | bytearray, **options: Any) -> Self:
        try:
            return super().model_validate_json(json_data, **options)
        except pydantic.ValidationError as error:
            raise refusal(error) from error

    def body(self) -> dict[str, Any]:
        """The JSON body: unset optional fields are left out so the service applies its defaults."""
        return self.model_dump(mode="json", exclude_none=True)


class User(_Request):
    id: str
    task_size: float
    local_cpu: float | None = None


class Server(_Request):
    id: str
    cpu: float


class Link(_Request):
    user: str
    server: str
    gain: float


class Params(_Request):
    bandwidth: float = 1.0
    noise_power: float = 1e-9
    cycles_per_bit: float = 1.0
    p_max: float = 1.0


class WarmStart(_Request):
    """One user's association in the previous slot; ``server`` None means it computed locally."""

    user: str
    server: str | None


def cell_form_problem(has_gains: bool, has_links: bool) -> str | None:
    """What is wrong with a cell's form, or None when it has exactly one of the two."""
    if has_gains and has_links:
        return "give exactly one of channel_gains and links, not both"
    if not (has_gains or has_links):
        return "one of channel_gains (dense) or links (sparse) is required"
    return None


class AllocateRequest(_Request):
    """``POST /allocate``: give exactly one of ``channel_gains`` (dense N×M) or ``links``."""

    users: list[User]
    servers: list[Server]
    channel_gains: list[list[float]] | None = None
    links: list[Link] | None = None
    params: Params | None = None
    solver: str | None = None
    model_version: str | None = None
    time_budget_ms: float | None = None
    warm_start: list[WarmStart] | None = None

    @model_validator(mode="after")
    def _one_cell_form(self) -> Self:
        problem = cell_form_problem(self.channel_gains is not None, self.links is not None)
        if problem:
            raise ValueError(problem)
        return self

    def body(self) -> dict[str, Any]:
        """The JSON body; a warm-start entry keeps its ``"server": null`` (computed locally)."""
        body = super().body()
        if self.warm_start is not None:
            body["warm_start"] = [entry.model_dump(mode="json") for entry in self.warm_start]
        return body


class BatchRequest(_Request):
    """``POST /allocate/batch``: several cells, each answered on its own."""

    cells: list[AllocateRequest]

    def body(self) -> dict[str, Any]:
        return {"cells": [cell.body() for cell in self.cells]}


class FinetuneRequest(_Request):
    """``POST /finetune``: every field is optional; the service fills in its defaults."""

    scenarios: list[AllocateRequest] | None = None
    use_recent_traffic: bool | None = None
    steps: int | None = None
    learning_rate: float | None = None
    seed: int | None = None


class LinkAllocation(_Response):
    """One link with a nonzero decision; ``server`` None is the share computed on the device."""

    user: str
    server: str | None
    offload: float
    power: float
    cpu: float


class UserDelay(_Response):
    id: str
    delay: float
    transmission_delay: float
    computing_delay: float


class DelaySummary(_Response):
    mean: float
    total: float
    max: float
    served: int = 0


class AllocateResponse(_Response):
    model_version: str | None
    solver: str
    pipeline: str | None = None
    allocations: list[LinkAllocation]
    users: list[UserDelay]
    unserved: list[str] = Field(default_factory=list)
    predicted_delay: DelaySummary
    inference_ms: float

    def association(self) -> dict[str, str | None]:
        """Each served user's main option: the server of its largest offload, or None when that
        is its own CPU; pass it as the next slot's ``warm_start``."""
        best: dict[str, LinkAllocation] = {}
        for row in self.allocations:
            if row.offload > 0 and (row.user not in best or row.offload > best[row.user].offload):
                best[row.user] = row
        return {user: row.server for user, row in best.items()}


class ErrorItem(_Response):
    """One cell's error in a batch answer: the service's error body."""

    error: dict[str, Any]

    @property
    def code(self) -> str:
        return str(self.error.get("code", ""))

    @property
    def message(self) -> str:
        return str(self.error.get("message", ""))


class BatchResponse(_Response):
    """One item per cell, in order: an :class:`AllocateResponse` or an :class:`ErrorItem`."""

    results: list[AllocateResponse | ErrorItem]

    @property
    def answers(self) -> list[AllocateResponse | None]:
        """The answers, None where that cell was refused."""
        return [item if isinstance(item, AllocateResponse) else None for item in self.results]


class FinetuneAccepted(_Response):
    job_id: str
    status_url: str


class JobProgress(_Response):
    step: int = 0
    total: int = 0


class JobValidation(_Response):
    active: float | None = None
    candidate: float | None = None
    decision: str | None = None  # the publish gate's: accepted or rejected
    reason: str | None = None


class Job(_Response):
    """``GET /finetune/{id}``."""

    job_id: str
    status: str
    progress: JobProgress = Field(default_factory=JobProgress)
    loss: list[float | None] = Field(default_factory=list)  # None: a step whose loss was not finite
    validation: JobValidation = Field(default_factory=JobValidation)
    model_version: str | None = None
    base_version: str | None = None
    data: dict[str, Any] = Field(default_factory=dict)
    error: str | None = None
    created_at: str | None = None
    started_at: str | None = None
    finished_at: str | None = None

    @property
    def finished(self) -> bool:
        """True once the job can no longer change (any status but queued or running)."""
        return self.status not in JOB_ACTIVE_STATUSES


class ModelVersion(_Response):
    """One version of the model store, with its metrics and lineage."""

    version: str
    active: bool = False
    serving: bool = False
    good: bool = True
    error: str | None = None
    parent: str | None = None
    lineage: list[str] = Field(default_factory=list)
    created_at: str | None = None
    metrics: dict[str, Any] = Field(default_factory=dict)
    training_data: dict[str, Any] = Field(default_factory=dict)
    config: dict[str, Any] = Field(default_factory=dict)
    sha256: str | None = None


class ModelList(_Response):
    """``GET /models``: the store's active pointer, the version serving requests, every version."""

    active: str | None = None
    serving: str | None = None
    versions: list[ModelVersion] = Field(default_factory=list)
