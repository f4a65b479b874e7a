"""Background fine-tuning: one job at a time, in its own process, with records on disk.

A job runs the fine-tune recipe (:mod:`service.core.training.finetune`) in a spawned process
(:mod:`.child`) with its own torch thread budget; this module only supervises it. A process rather than a thread, because a
training loop of small tensor ops holds the GIL most of the time and would stall the
event loop and the /allocate solver threads. The child publishes its candidate into the
model store (not activated) only when its mean delay on the held-out scenarios is no
worse than the base model's; the parent then activates it. Progress, loss, validation
and the outcome come back over a queue, and the parent keeps one JSON record per job
under ``<model store>/jobs/``. A record still ``queued`` or ``running`` when the service
starts belongs to a process that died with the previous service; it is marked ``failed``
with the reason, so no job silently disappears, unless the store holds the version that job
published, which it then names (:mod:`.reconcile`). A job whose cancel was accepted ends
``cancelled``, with the gate's figures when it got that far.
"""

from __future__ import annotations

import contextvars
import gc
import logging
import math
import multiprocessing
import os
import queue
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import replace
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from model_store.files import atomic_write

from .child import JobSpec, PublishGuard, training_process_main
from .reconcile import reconcile
from .records import JobRecord, JobStatus, Progress, Validation, now, wait_until_finished

log = logging.getLogger(__name__)

# Progress is persisted at most this often; status changes are persisted at once.
PERSIST_INTERVAL_S = 1.0
CANCEL_GRACE_S = 10.0


class JobConflict(Exception):
    """Another job is queued or running."""


class UnknownJob(LookupError):
    pass


class StoreUnwritable(OSError):
    """The model store could not be written (read-only or full): a job's record, so no job was
    made, or the active pointer, so the serving model is unchanged."""


class JobFinished(Exception):
    """The job has already ended, or committed to publishing, and cannot be cancelled."""


def _finite_or_none(value: float) -> float | None:
    """JSON has no NaN: a step whose loss was not finite (and was skipped) is recorded as null."""
    return value if math.isfinite(value) else None


class JobRunner:
    """Starts, follows, cancels and records fine-tune jobs.

    ``on_candidate(version, base_version)`` is called from the runner's thread when a job
    published a candidate; it activates it and returns a note when it did not (or raises).
    ``on_finished(status)`` is called once per finished job (metrics). ``waiting(job_id)``
    says whether a ``queued`` record is still waiting in the store's queue for this runner
    (the writer of :mod:`service.cluster`), so recovery leaves it queued rather than lost.
    ``published`` maps job ids to the versions their manifests name (:func:`.reconcile.published_by_job`):
    the records of earlier runs are reconciled with it (:func:`.reconcile.reconcile`).
    """

    def __init__(
        self,
        jobs_dir: Path,
        on_candidate: Callable[[str, str], str | None],
        on_finished: Callable[[str], None] = lambda status: None,
        waiting: Callable[[str], bool] = lambda job_id: False,
        published: Mapping[str, str] | None = None,
    ) -> None:
        self.jobs_dir = Path(jobs_dir)
        self.on_candidate = on_candidate
        self.on_finished = on_finished
        self.waiting = waiting
        self._lock = threading.Lock()
        self._records: dict[str, JobRecord] = {}
        self._current: _RunningJob | None = None
        self.shutting_down = False
        self._recover(published or {})

    # -- API used by the routes -----------------------------------------------------------

    def submit(self, spec: JobSpec, record: JobRecord | None = None) -> JobRecord:
        """Start a job; ``record`` is its queued record when someone else created it (a
        replica, through the store's queue), else a new one is made."""
        with self._lock:
            if self._current is not None and not self._current.record.finished:
                raise JobConflict(
                    f"job {self._current.record.job_id} is {self._current.record.status}; one job runs at a time"
                )
            record = record or JobRecord.queued(spec.steps, spec.base_version, spec.data)
            try:
                self._persist(record)
            except OSError as error:  # nothing registered: no phantom "queued" job
                raise StoreUnwritable(f"cannot write the job record into the model store: {error}") from error
            self._records[record.job_id] = record
            # The job's id goes into its version's manifest, for reconcile() after a crash.
            job = self._current = _RunningJob(self, record, replace(spec, job_id=record.job_id))
        job.start()
        log.info("fine-tune job %s queued", record.job_id, extra={"job_id": record.job_id})
        return self.get(record.job_id)

    def get(self, job_id: str) -> JobRecord:
        """A copy of the job's record (the live one keeps changing on the follower thread)."""
        with self._lock:
            if job_id not in self._records:
                raise UnknownJob(f"unknown fine-tune job {job_id!r}")
            return self._records[job_id].model_copy(deep=True)

    def cancel(self, job_id: str) -> JobRecord:
        with self._lock:
            record = self._records.get(job_id)
            if record is None:
                raise UnknownJob(f"unknown fine-tune job {job_id!r}")
            if record.finished:
                raise JobFinished(f"job {job_id} already ended: {record.status}")
            current = self._current
        if current is not None and current.record is record and not current.cancel():
            raise JobFinished(f"job {job_id} has already committed to publishing its candidate")
        return self.get(job_id)

    def recent(self, limit: int) -> list[JobRecord]:
        """Copies of the newest ``limit`` jobs' records, newest first."""
        with self._lock:
            newest = sorted(self._records.values(), key=lambda record: record.created_at, reverse=True)[:limit]
            return [record.model_copy(deep=True) for record in newest]

    def busy(self) -> bool:
        with self._lock:
            return self._current is not None and not self._current.record.finished

    def shutdown(self, timeout: float = CANCEL_GRACE_S) -> None:
        """Stop the running job (if any) and wait for it to end: it is recorded ``failed``
        (interrupted), unless it had already committed to publishing, which it then finishes."""
        self.shutting_down = True
        current = self._current
        if current is not None and self.busy():
            current.cancel()
            current.join(timeout)

    def wait(self, job_id: str, timeout: float) -> JobRecord:
        """Block until the job ends (benchmarks and tests)."""
        return wait_until_finished(self.get, job_id, timeout)

    # -- used by _RunningJob ----------------------------------------------------------------

    def update(self, record: JobRecord, persist: bool = True, **changes: Any) -> None:
        with self._lock:
            for name, value in changes.items():
                setattr(record, name, value)
            if persist:
                try:
                    self._persist(record)
                except OSError as error:  # the job goes on; GET /finetune answers from memory
                    log.error("cannot persist fine-tune job record %s: %s", record.job_id, error)

    def finish(self, record: JobRecord, status: JobStatus, **changes: Any) -> None:
        self.update(record, status=status, finished_at=now(), **changes)
        log.info(
            "fine-tune job %s %s",
            record.job_id,
            status,
            extra={
                "job_id": record.job_id,
                "status": status,
                "validation": record.validation.model_dump(),
                "model_version": record.model_version,
                "error": record.error,
            },
        )
        self.on_finished(status)

    # -- persistence --------------------------------------------------------------------------

    def _persist(self, record: JobRecord) -> None:
        self.jobs_dir.mkdir(parents=True, exist_ok=True)
        atomic_write(self.jobs_dir / f"{record.job_id}.json", record.model_dump_json(indent=1).encode())

    def _recover(self, published: Mapping[str, str]) -> None:
        if not self.jobs_dir.is_dir():
            return
        for path in sorted(self.jobs_dir.glob("*.json")):
            try:
                record = JobRecord.model_validate_json(path.read_bytes())
            except (OSError, ValidationError) as error:
                log.error("unreadable fine-tune job record %s skipped: %s", path, error)
                continue
            waiting = record.status == "queued" and self.waiting(record.job_id)
            if not waiting and reconcile(record, published, "service"):
                self._persist(record)
            self._records[record.job_id] = record


class _RunningJob:
    """One job: the spawned training process and the thread that follows its messages."""

    def __init__(self, runner: JobRunner, record: JobRecord, spec: JobSpec) -> None:
        self.runner = runner
        self.record = record
        self.spec = spec
        context = multiprocessing.get_context("spawn")
        self.messages = context.Queue()
        self.guard = PublishGuard(context)
        self.cancelled = self.guard.cancelled
        self.process = context.Process(
            target=training_process_main,
            args=(spec, self.messages, self.guard, os.getpid()),
            name=f"finetune-{record.job_id}",
            daemon=True,
        )
        # The follower runs in the submitting request's context, so its log lines carry that request id.
        follower_context = contextvars.copy_context()
        self.thread = threading.Thread(
            target=follower_context.run, args=(self._follow,), name=f"finetune-follow-{record.job_id}", daemon=True
        )

    def start(self) -> None:
        self.thread.start()

    def cancel(self) -> bool:
        """False when the job has already committed to publishing (see :class:`PublishGuard`),
        or has ended and released its guard."""
        guard = getattr(self, "guard", None)
        return guard is not None and guard.cancel(timeout=CANCEL_GRACE_S)

    def join(self, timeout: float) -> None:
        self.thread.join(timeout)

    def _follow(self) -> None:
        try:
            self._run()
        finally:
            self._release()

    def _run(self) -> None:
        record = self.record
        if self.cancelled.is_set():
            self.runner.finish(record, "cancelled")
            return
        try:
            self.process.start()
        except Exception as error:  # a job that cannot start is a failed job, not a crashed service
            self.runner.finish(record, "failed", error=f"could not start the training process: {error}")
            return
        self.runner.update(record, status="running", started_at=now())
        outcome = self._drain()
        self.process.join(CANCEL_GRACE_S)
        if self.process.is_alive():
            self.process.terminate()
            self.process.join(CANCEL_GRACE_S)
        self._conclude(outcome)

    def _release(self) -> None:
        """Free the queue's and the guard's semaphores now. uvicorn ends a SIGTERM'd server by
        re-raising the signal, so no atexit finalizer runs, and the resource tracker would
        print a "leaked semaphore" line into the JSON log; each semaphore is unlinked when its
        last reference goes, and the job's are all here (the process object keeps its
        arguments)."""
        self.messages.close()
        self.messages.join_thread()
        if not self.process.is_alive():
            self.process.close()
        del self.messages, self.guard, self.cancelled, self.process
        gc.collect()  # the queue's feeder and finalizer objects refer to each other

    def _drain(self) -> dict | None:
        """Apply progress messages until the final one; None if the process died without one."""
        last_persist = 0.0
        cancel_requested_at: float | None = None
        while True:
            try:
                message = self.messages.get(timeout=0.2)
            except queue.Empty:
                if not self.process.is_alive():
                    return None
                if self.cancelled.is_set():
                    cancel_requested_at = cancel_requested_at or time.monotonic()
                    if time.monotonic() - cancel_requested_at > CANCEL_GRACE_S:
                        self.process.terminate()
                        return {"kind": "done", "status": "cancelled"}
                continue
            kind = message["kind"]
            if kind == "done":
                return message
            if kind == "step":
                now = time.monotonic()
                persist = now - last_persist >= PERSIST_INTERVAL_S
                last_persist = now if persist else last_persist
                self.runner.update(
                    self.record,
                    persist=persist,
                    progress=Progress(step=message["step"], total=message["total"]),
                    loss=[*self.record.loss, _finite_or_none(message["loss"])],
                )
            elif kind == "validation":
                self.runner.update(self.record, validation=Validation(**message["validation"]))

    def _conclude(self, outcome: dict | None) -> None:
        record = self.record
        if outcome is None:
            self.runner.finish(record, "failed", error=f"the training process exited with code {self.process.exitcode}")
            return
        status = outcome["status"]
        if status == "succeeded":
            version = outcome["version"]
            try:
                note = self.runner.on_candidate(version, self.spec.base_version)
            except Exception as error:
                self.runner.finish(
                    record,
                    "failed",
                    model_version=version,
                    error=f"candidate {version} was published but could not be activated: {error}",
                )
                return
            self.runner.finish(record, "succeeded", model_version=version, error=note)
        elif self.runner.shutting_down and (status == "cancelled" or self.cancelled.is_set()):
            self.runner.finish(record, "failed", error="interrupted: the service shut down while the job ran")
        elif self.cancelled.is_set():
            # An accepted cancel (DELETE answered 200) ends cancelled, even when the gate had
            # already rejected the candidate; the record keeps the gate's figures.
            self.runner.finish(record, "cancelled")
        else:
            self.runner.finish(record, status, error=outcome.get("error"))
