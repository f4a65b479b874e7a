"""The store's request queue and job records, as replicas see them.

A request is a JSON file ``queue/<ns>-<kind>-<key>.json`` written atomically; names sort by
creation time, so the writer carries them out oldest first. A fine-tune's cells travel in a
sibling ``.pt`` (tensors only) written before its request, so a request never names missing
data. The writer removes a request once it is carried out; a fine-tune's request stays until
its job has ended, so "a fine-tune request is pending" is exactly "a job is queued or
running", the check that keeps two fine-tunes from ever running at once. That check and the
enqueue happen under an exclusive ``flock`` on ``queue.lock``, so two replicas racing each
other cannot both enqueue.

:class:`StoreJobs` gives a replica's routes the interface of :class:`service.jobs.JobRunner`
(``submit``, ``get``, ``cancel``, ``busy``) over these files.
"""

from __future__ import annotations

import fcntl
import json
import logging
import os
import re
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Literal

from pydantic import ValidationError

from model_store.files import atomic_write
from service.core.problem.arrays import scenario_arrays, scenario_from_arrays
from service.infra.storage import load_checkpoint, save_checkpoint
from service.jobs import JobConflict, JobFinished, JobRecord, JobSpec, UnknownJob
from service.jobs.records import now, wait_until_finished

from . import QUEUE_LOCK, jobs_dir, queue_dir

if TYPE_CHECKING:
    from service.core.training import PublishGate

log = logging.getLogger(__name__)

RequestKind = Literal["finetune", "activate"]
_REQUEST_NAME = re.compile(r"(\d{20})-(finetune|activate)-([0-9A-Za-z]{1,40})\.json")
_JOB_ID = re.compile(r"[0-9a-f]{16}")


@dataclass(frozen=True)
class QueuedRequest:
    """One request file: its kind, its key (a job id or a version id) and its JSON payload."""

    path: Path
    kind: RequestKind
    key: str
    payload: dict

    @property
    def cells_path(self) -> Path:
        return self.path.with_suffix(".pt")

    def remove(self) -> None:
        self.path.unlink(missing_ok=True)
        self.cells_path.unlink(missing_ok=True)


def _request_path(root: Path, kind: RequestKind, key: str) -> Path:
    return queue_dir(root) / f"{time.time_ns():020d}-{kind}-{key}.json"


def enqueue_activation(root: Path, version: str) -> QueuedRequest:
    """Ask the writer to point the store at ``version``."""
    path = _request_path(root, "activate", version)
    payload = {"kind": "activate", "version": version, "created_at": now()}
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, json.dumps(payload).encode())
    return QueuedRequest(path, "activate", version, payload)


def pending(root: Path) -> list[QueuedRequest]:
    """Every readable request, oldest first (temporaries and unreadable files skipped)."""
    directory = queue_dir(root)
    if not directory.is_dir():
        return []
    requests = []
    for path in sorted(directory.iterdir()):
        match = _REQUEST_NAME.fullmatch(path.name)
        if match is None:
            continue
        try:
            payload = json.loads(path.read_text())
        except FileNotFoundError:  # carried out between listing and reading
            continue
        except (OSError, ValueError) as error:
            log.error("unreadable request %s skipped: %s", path, error)
            continue
        requests.append(QueuedRequest(path, match.group(2), match.group(3), payload))  # type: ignore[arg-type]
    return requests


def pending_finetunes(root: Path) -> list[QueuedRequest]:
    return [request for request in pending(root) if request.kind == "finetune"]


@contextmanager
def queue_lock(root: Path) -> Iterator[None]:
    """Exclusive ``flock`` on ``<root>/queue.lock`` for the block (works across NFS clients)."""
    Path(root).mkdir(parents=True, exist_ok=True)
    fd = os.open(Path(root) / QUEUE_LOCK, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # closing the descriptor releases the lock


# -- job specs as files ------------------------------------------------------------------------


def save_spec(request_path: Path, spec: JobSpec) -> dict:
    """Write the spec's cells beside the request (tensors only) and return its JSON part."""
    cells = {
        "train": [scenario_arrays(cell) for cell in spec.train],
        "held_out": [scenario_arrays(cell) for cell in spec.held_out],
    }
    save_checkpoint(cells, request_path.with_suffix(".pt"))
    return {
        "base_version": spec.base_version,
        "steps": spec.steps,
        "learning_rate": spec.learning_rate,
        "seed": spec.seed,
        "data": spec.data,
        "gate": asdict(spec.gate),
    }


def load_spec(request: QueuedRequest, store_root: Path, threads: int, niceness: int) -> JobSpec:
    """The :class:`JobSpec` of a fine-tune request, run with the writer's own store and threads."""
    cells = load_checkpoint(request.cells_path)
    job = request.payload["spec"]
    return JobSpec(
        str(store_root),
        str(job["base_version"]),
        [scenario_from_arrays(cell) for cell in cells["train"]],
        [scenario_from_arrays(cell) for cell in cells["held_out"]],
        int(job["steps"]),
        float(job["learning_rate"]),
        int(job["seed"]),
        threads,
        dict(job["data"]),
        niceness,
        _publish_gate(job["gate"]),
    )


def _publish_gate(gate: dict) -> PublishGate:
    """The job's gate; service.core.training is imported here, by the trainer that runs the
    job, not by every server that imports this module for its queue (start-up, issue 18)."""
    from service.core.training import PublishGate

    return PublishGate(**gate)


# -- records ---------------------------------------------------------------------------------


def record_path(root: Path, job_id: str) -> Path:
    if not _JOB_ID.fullmatch(job_id):
        raise UnknownJob(f"unknown fine-tune job {job_id!r}")
    return jobs_dir(root) / f"{job_id}.json"


def cancel_marker(root: Path, job_id: str) -> Path:
    return jobs_dir(root) / f"{job_id}.cancel"


def read_record(root: Path, job_id: str) -> JobRecord:
    try:
        return JobRecord.model_validate_json(record_path(root, job_id).read_bytes())
    except FileNotFoundError:
        raise UnknownJob(f"unknown fine-tune job {job_id!r}") from None
    except (OSError, ValidationError) as error:
        raise UnknownJob(f"fine-tune job {job_id!r} has an unreadable record: {error}") from None


def write_record(root: Path, record: JobRecord) -> None:
    jobs_dir(root).mkdir(parents=True, exist_ok=True)
    atomic_write(record_path(root, record.job_id), record.model_dump_json(indent=1).encode())


class StoreJobs:
    """A replica's fine-tune jobs: records and requests in the store, run by the writer."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)

    def busy(self) -> bool:
        return bool(pending_finetunes(self.root))

    def submit(self, spec: JobSpec) -> JobRecord:
        """Record the job as queued and leave its request for the writer; raises
        :class:`JobConflict` when a job is queued or running anywhere."""
        with queue_lock(self.root):
            waiting = pending_finetunes(self.root)
            if waiting:
                raise JobConflict(f"job {waiting[0].key} is queued or running; one job runs at a time")
            record = JobRecord.queued(spec.steps, spec.base_version, spec.data)
            path = _request_path(self.root, "finetune", record.job_id)
            path.parent.mkdir(parents=True, exist_ok=True)
            payload = {"kind": "finetune", "job_id": record.job_id, "spec": save_spec(path, spec), "created_at": now()}
            write_record(self.root, record)
            atomic_write(path, json.dumps(payload).encode())
        log.info("fine-tune job %s queued for the writer", record.job_id, extra={"job_id": record.job_id})
        return record

    def get(self, job_id: str) -> JobRecord:
        return read_record(self.root, job_id)

    def recent(self, limit: int) -> list[JobRecord]:
        """The newest ``limit`` jobs' records in the store, newest first (unreadable ones skipped)."""
        records = []
        for path in jobs_dir(self.root).glob("*.json"):
            try:
                records.append(JobRecord.model_validate_json(path.read_bytes()))
            except (OSError, ValidationError):  # written or rotated meanwhile: the next poll has it
                continue
        return sorted(records, key=lambda record: record.created_at, reverse=True)[:limit]

    def cancel(self, job_id: str) -> JobRecord:
        """Leave a cancel marker the writer honours; the record says ``cancelled`` once it has."""
        record = read_record(self.root, job_id)
        if record.finished:
            raise JobFinished(f"job {job_id} already ended: {record.status}")
        atomic_write(cancel_marker(self.root, job_id), b"cancel\n")
        return record

    def wait(self, job_id: str, timeout: float) -> JobRecord:
        return wait_until_finished(self.get, job_id, timeout)

    def shutdown(self) -> None:
        """Nothing runs here: the writer owns the jobs."""
