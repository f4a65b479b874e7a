"""A fine-tune job's record: what ``GET /finetune/{id}`` answers and what is kept on disk."""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Literal

from pydantic import BaseModel, Field

JobStatus = Literal["queued", "running", "succeeded", "rejected", "failed", "cancelled"]
FINAL_STATUSES: tuple[JobStatus, ...] = ("succeeded", "rejected", "failed", "cancelled")


def now() -> str:
    return datetime.now(UTC).isoformat(timespec="milliseconds")


class Progress(BaseModel):
    step: int
    total: int


class Validation(BaseModel):
    """The publish gate's figures (docs/OPERATIONS.md, "Fine-tuning"): the held-out mean delays
    of the active model and of the candidate, the held-out size, the geometric-mean delay
    ratio candidate / active (``change``, below 1 is better), the same per reference family,
    and the decision with its reason."""

    active: float | None = None
    candidate: float | None = None
    held_out: int | None = None
    change: float | None = None
    reference: dict[str, dict[str, float | None]] = Field(default_factory=dict)
    decision: str | None = None
    reason: str | None = None


class JobRecord(BaseModel):
    """One job, from queued to its final status; persisted as JSON under ``<store>/jobs/``."""

    job_id: str
    status: JobStatus
    progress: Progress
    loss: list[float | None] = Field(
        description="training loss per step; null where the loss was not finite and the step was skipped"
    )
    validation: Validation = Field(default_factory=Validation)
    model_version: str | None = Field(None, description="the published candidate, when the job succeeded")
    base_version: str
    data: dict = Field(
        description="how many scenarios came from the body and from recent traffic, "
        "and how many were trained on and held out"
    )
    error: str | None = None
    created_at: str = Field(default_factory=now)
    started_at: str | None = None
    finished_at: str | None = None

    @property
    def finished(self) -> bool:
        return self.status in FINAL_STATUSES
