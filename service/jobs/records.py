"""A fine-tune job's record: what ``GET /finetune/{id}`` answers and what is kept on disk."""

from __future__ import annotations

import time
import uuid
from collections.abc import Callable
from datetime import UTC, datetime
from typing import Literal

from pydantic import BaseModel, Field

JobStatus = Literal["queued", "running", "succeeded", "rejected", "failed", "cancelled"]
FINAL_STATUSES: tuple[JobStatus, ...] = ("succeeded", "rejected", "failed", "cancelled")


def now() -> str:
    return datetime.now(UTC).isoformat(timespec="milliseconds")


class Progress(BaseModel):
    """How far training has got."""

    step: int = Field(description="optimiser steps done")
    total: int = Field(description="optimiser steps asked for")


class Validation(BaseModel):
    """The publish gate's figures (docs/OPERATIONS.md, "Fine-tuning"): the held-out mean delays
    of the active model and of the candidate, the held-out size, the geometric-mean delay
    ratio candidate / active (``change``, below 1 is better), the same per reference family,
    and the decision with its reason."""

    active: float | None = Field(None, description="the serving model's mean delay on the held-out cells, in s")
    candidate: float | None = Field(None, description="the candidate's mean delay on the held-out cells, in s")
    held_out: int | None = Field(None, description="held-out cells the gate judged on")
    change: float | None = Field(
        None, description="geometric mean over the held-out cells of candidate / active delay (below 1: better)"
    )
    reference: dict[str, dict[str, float | None]] = Field(
        default_factory=dict,
        description="per family of the store's fixed reference set: active and candidate mean delay (s) and change",
    )
    decision: str | None = Field(None, description="accepted or rejected")
    reason: str | None = Field(None, description="why, in words")


class JobRecord(BaseModel):
    """One job, from queued to its final status; kept across restarts."""

    # Persisted as JSON under ``<store>/jobs/``.

    job_id: str = Field(description="the job's id")
    status: JobStatus = Field(description="queued, running, then succeeded, rejected, failed or cancelled")
    progress: Progress = Field(description="optimiser steps done and asked for")
    loss: list[float | None] = Field(
        description="training loss per step; null where the loss was not finite and the step was skipped"
    )
    validation: Validation = Field(default_factory=Validation, description="the publish gate's figures")
    model_version: str | None = Field(None, description="the published candidate, when the job succeeded")
    base_version: str = Field(description="the model version it fine-tunes")
    data: dict = Field(
        description="how many scenarios came from the body and from recent traffic, "
        "and how many were trained on and held out"
    )
    error: str | None = Field(None, description="why it failed or was rejected, or a note; null otherwise")
    created_at: str = Field(default_factory=now, description="when it was queued, ISO 8601 UTC")
    started_at: str | None = Field(None, description="when training started, ISO 8601 UTC")
    finished_at: str | None = Field(None, description="when it ended, ISO 8601 UTC")

    @property
    def finished(self) -> bool:
        return self.status in FINAL_STATUSES

    @classmethod
    def queued(cls, steps: int, base_version: str, data: dict) -> JobRecord:
        """A new job's first record, under a fresh id."""
        return cls(
            job_id=uuid.uuid4().hex[:16],
            status="queued",
            progress=Progress(step=0, total=steps),
            loss=[],
            base_version=base_version,
            data=data,
        )


def wait_until_finished(get: Callable[[str], JobRecord], job_id: str, timeout: float) -> JobRecord:
    """Poll ``get(job_id)`` until the job ends (benchmarks and tests); TimeoutError after ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        record = get(job_id)
        if record.finished:
            return record
        time.sleep(0.05)
    raise TimeoutError(f"job {job_id} did not finish in {timeout} s")
