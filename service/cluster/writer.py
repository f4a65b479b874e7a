"""The one writer: ``lognn trainer`` carries out the store's queue under the writer lease.

On taking the lease (:class:`service.cluster.lease.WriterLease`) it cleans what interrupted
writes left in the store (only the writer may: a replica on another host cannot tell
whether a pid in a temporary's name is alive), settles the jobs a dead writer left
(``running`` ones failed as lost, or succeeded when the store holds the version they
published, their requests removed; ``queued`` ones with a request kept, to run now), then polls ``queue/`` every :data:`POLL_INTERVAL_S`:

- an ``activate`` request points the store at its version (after a load check) and is removed;
- a ``finetune`` request runs through the usual :class:`service.jobs.JobRunner` (one job at a
  time, in its own process), which records progress in ``jobs/<id>.json``; an accepted
  candidate is activated when the active version is still the job's base; the request is
  removed when the job has ended. A ``jobs/<id>.cancel`` marker cancels it.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from pathlib import Path

from model_store import StoreError
from service.infra.settings import Settings
from service.infra.storage import open_store
from service.jobs import JobConflict, JobFinished, JobRunner, UnknownJob
from service.jobs.reconcile import published_by_job, reconcile
from service.jobs.records import now

from .lease import WriterLease
from .queue import QueuedRequest, cancel_marker, load_spec, pending, pending_finetunes, read_record, write_record
from .traffic import prune_stale_replicas

log = logging.getLogger(__name__)

POLL_INTERVAL_S = 0.2
PRUNE_EVERY_S = 3600.0


class Writer:
    """The trainer process's work: take the lease, then carry out requests until stopped."""

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        self.root = Path(settings.model_store)
        self.store = open_store(self.root)
        self.lease = WriterLease(self.root)
        self.jobs: JobRunner | None = None
        self._running_job: str | None = None
        self._last_prune = 0.0

    def run(self, stop: threading.Event) -> None:
        """Wait for the lease (standby), then serve the queue until ``stop`` is set."""
        if not self.lease.acquire(stop):
            return
        try:
            self.lease.start_heartbeat()
            self.take_over()
            while not stop.is_set():
                self.step()
                stop.wait(POLL_INTERVAL_S)
        finally:
            if self.jobs is not None:
                self.jobs.shutdown()
            self.lease.release()

    def take_over(self) -> None:
        """Clean temporaries, settle a dead writer's jobs, and start the job runner."""
        self.store.clean_temporaries()
        published = published_by_job(self.store)
        waiting = self._settle_requests(published)
        self.jobs = JobRunner(
            self.root / "jobs",
            on_candidate=self._activate_candidate,
            on_finished=lambda status: None,
            waiting=lambda job_id: job_id in waiting,
            published=published,
        )

    def _settle_requests(self, published: dict[str, str]) -> set[str]:
        """Requests of jobs that already ended, or that a dead writer was running, are removed
        (the running ones reconciled with the versions jobs ``published``, else recorded as
        lost); returns the job ids still waiting to run."""
        waiting = set()
        for request in pending_finetunes(self.root):
            try:
                record = read_record(self.root, request.key)
            except UnknownJob as error:
                log.error("fine-tune request %s has no readable record (%s); removed", request.path.name, error)
                request.remove()
                continue
            if record.status == "queued":
                waiting.add(record.job_id)
                continue
            if reconcile(record, published, "writer"):
                write_record(self.root, record)
            request.remove()
        return waiting

    def step(self) -> None:
        """Carry out what the queue holds now, oldest first."""
        for request in pending(self.root):
            if request.kind == "activate":
                self._activate(request)
            else:
                self._fine_tune(request)
        self._honour_cancel()
        if time.monotonic() - self._last_prune > PRUNE_EVERY_S:
            prune_stale_replicas(self.root)
            self._last_prune = time.monotonic()

    def _activate(self, request: QueuedRequest) -> None:
        version = str(request.payload.get("version"))
        try:
            self.store.activate(version)
        except StoreError as error:
            log.error("activation of version %s refused: %s", version, error)
        request.remove()

    def _fine_tune(self, request: QueuedRequest) -> None:
        assert self.jobs is not None
        job_id = request.key
        if self._running_job == job_id:
            if self.jobs.get(job_id).finished:
                request.remove()
                cancel_marker(self.root, job_id).unlink(missing_ok=True)
                self._running_job = None
            return
        if self.jobs.busy():
            return  # one job at a time: it waits for the running one
        try:
            record = read_record(self.root, job_id)
        except UnknownJob as error:
            log.error("fine-tune request %s has no readable record (%s); removed", request.path.name, error)
            request.remove()
            return
        if record.finished:
            request.remove()
            return
        if cancel_marker(self.root, job_id).exists():
            record.status, record.finished_at = "cancelled", now()
            write_record(self.root, record)
            request.remove()
            cancel_marker(self.root, job_id).unlink(missing_ok=True)
            log.info("fine-tune job %s cancelled before it started", job_id)
            return
        try:
            spec = load_spec(request, self.root, self.settings.finetune_threads, self.settings.finetune_niceness)
        except Exception as error:  # a request we cannot read is a failed job, not a dead writer
            record.status, record.finished_at = "failed", now()
            record.error = f"the writer could not read the job's request: {type(error).__name__}: {error}"
            write_record(self.root, record)
            request.remove()
            return
        try:
            self.jobs.submit(spec, record=record)
        except JobConflict:
            return
        self._running_job = job_id
        log.info("fine-tune job %s started by the writer", job_id, extra={"job_id": job_id})

    def _honour_cancel(self) -> None:
        job_id = self._running_job
        if job_id is None or self.jobs is None or not cancel_marker(self.root, job_id).exists():
            return
        with contextlib.suppress(JobFinished, UnknownJob):  # it ended meanwhile
            self.jobs.cancel(job_id)

    def _activate_candidate(self, version: str, base_version: str) -> str | None:
        active = self.store.active_version()
        if active != base_version:
            note = (
                f"published as version {version} but not activated: the active version changed from "
                f"{base_version} to {active} while the job ran"
            )
            log.warning(note)
            return note
        self.store.activate(version)
        return None
