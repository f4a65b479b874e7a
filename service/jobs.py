"""Background fine-tuning: one job at a time, in its own process, with records on disk.

A job trains a copy of the serving model with :func:`service.training.fit` in a spawned
process with its own torch thread budget. A process rather than a thread, because a
training loop of small tensor ops holds the GIL most of the time and would stall the
event loop and the /allocate solver threads. The child publishes its candidate into the
model store (not activated) only when its mean delay on the held-out scenarios is no
worse than the base model's; the parent then activates it. Progress, loss, validation
and the outcome come back over a queue, and the parent keeps one JSON record per job
under ``<model store>/jobs/``. A record still ``queued`` or ``running`` when the service
starts belongs to a process that died with the previous service; it is marked ``failed``
with the reason, so no job silently disappears.
"""

from __future__ import annotations

import copy
import json
import logging
import math
import multiprocessing
import os
import queue
import threading
import time
import uuid
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable

import torch

from model_store.store import ModelStore
from service.allocator import DEFAULT_PIPELINE
from service.model import LOGNN
from service.problem import Scenario
from service.training import Callback, TrainConfig, fit, mean_delay

log = logging.getLogger(__name__)

FINAL_STATUSES = ("succeeded", "rejected", "failed", "cancelled")
# Progress is persisted at most this often; status changes are persisted at once.
PERSIST_INTERVAL_S = 1.0
CANCEL_GRACE_S = 10.0


class JobConflict(Exception):
    """Another job is queued or running."""


class UnknownJob(LookupError):
    pass


class JobFinished(Exception):
    """The job has already ended and cannot be cancelled."""


@dataclass(frozen=True)
class JobSpec:
    """Everything the training process needs; pickled to the spawned child."""

    store_root: str
    base_version: str
    train: list[Scenario]
    held_out: list[Scenario]
    steps: int
    learning_rate: float
    seed: int
    threads: int
    data: dict
    niceness: int = 19


def _finite_or_none(value: float) -> float | None:
    """JSON has no NaN: a step whose loss was not finite (and was skipped) is recorded as null."""
    return value if math.isfinite(value) else None


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="milliseconds")


class JobRunner:
    """Starts, follows, cancels and records fine-tune jobs.

    ``on_candidate(version, base_version)`` is called from the runner's thread when a job
    published a candidate; it activates it and returns a note when it did not (or raises).
    ``on_finished(status)`` is called once per finished job (metrics).
    """

    def __init__(self, jobs_dir: Path, on_candidate: Callable[[str, str], str | None],
                 on_finished: Callable[[str], None] = lambda status: None) -> None:
        self.jobs_dir = Path(jobs_dir)
        self.on_candidate = on_candidate
        self.on_finished = on_finished
        self._lock = threading.Lock()
        self._records: dict[str, dict] = {}
        self._current: _RunningJob | None = None
        self._recover()

    # -- API used by the routes -----------------------------------------------------------

    def submit(self, spec: JobSpec) -> dict:
        with self._lock:
            if self._current is not None and self._current.record["status"] not in FINAL_STATUSES:
                raise JobConflict(f"job {self._current.record['job_id']} is "
                                  f"{self._current.record['status']}; one job runs at a time")
            record = {"job_id": uuid.uuid4().hex[:16], "status": "queued",
                      "progress": {"step": 0, "total": spec.steps}, "loss": [],
                      "validation": {"active": None, "candidate": None}, "model_version": None,
                      "base_version": spec.base_version, "data": spec.data, "error": None,
                      "created_at": _now(), "started_at": None, "finished_at": None}
            self._records[record["job_id"]] = record
            self._persist(record)
            job = self._current = _RunningJob(self, record, spec)
        job.start()
        log.info("fine-tune job %s queued", record["job_id"], extra={"job_id": record["job_id"]})
        return self.get(record["job_id"])

    def get(self, job_id: str) -> dict:
        with self._lock:
            if job_id not in self._records:
                raise UnknownJob(f"unknown fine-tune job {job_id!r}")
            return json.loads(json.dumps(self._records[job_id]))

    def cancel(self, job_id: str) -> dict:
        with self._lock:
            record = self._records.get(job_id)
            if record is None:
                raise UnknownJob(f"unknown fine-tune job {job_id!r}")
            if record["status"] in FINAL_STATUSES:
                raise JobFinished(f"job {job_id} already ended: {record['status']}")
            current = self._current
        if current is not None and current.record is record:
            current.cancel()
        return self.get(job_id)

    def busy(self) -> bool:
        with self._lock:
            return self._current is not None and self._current.record["status"] not in FINAL_STATUSES

    def shutdown(self, timeout: float = CANCEL_GRACE_S) -> None:
        """Cancel the running job (if any) and wait for it to end."""
        current = self._current
        if current is not None and self.busy():
            current.cancel()
            current.join(timeout)

    def wait(self, job_id: str, timeout: float) -> dict:
        """Block until the job ends (benchmarks and tests)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            record = self.get(job_id)
            if record["status"] in FINAL_STATUSES:
                return record
            time.sleep(0.05)
        raise TimeoutError(f"job {job_id} did not finish in {timeout} s")

    # -- used by _RunningJob ----------------------------------------------------------------

    def update(self, record: dict, persist: bool = True, **changes) -> None:
        with self._lock:
            record.update(changes)
            if persist:
                self._persist(record)

    def finish(self, record: dict, status: str, **changes) -> None:
        self.update(record, status=status, finished_at=_now(), **changes)
        log.info("fine-tune job %s %s", record["job_id"], status,
                 extra={"job_id": record["job_id"], "status": status, "validation": record["validation"],
                        "model_version": record["model_version"], "error": record["error"]})
        self.on_finished(status)

    # -- persistence --------------------------------------------------------------------------

    def _persist(self, record: dict) -> None:
        self.jobs_dir.mkdir(parents=True, exist_ok=True)
        path = self.jobs_dir / f"{record['job_id']}.json"
        temporary = path.with_suffix(".json.tmp")
        temporary.write_text(json.dumps(record, indent=1))
        os.replace(temporary, path)

    def _recover(self) -> None:
        if not self.jobs_dir.is_dir():
            return
        for path in sorted(self.jobs_dir.glob("*.json")):
            try:
                record = json.loads(path.read_text())
                job_id = record["job_id"]
            except (OSError, ValueError, KeyError, TypeError):
                log.error("unreadable fine-tune job record %s skipped", path)
                continue
            if record.get("status") not in FINAL_STATUSES:
                record.update(status="failed", finished_at=_now(),
                              error=f"lost: the service stopped while this job was {record.get('status')}")
                self._persist(record)
                log.warning("fine-tune job %s was lost in a restart", job_id, extra={"job_id": job_id})
            self._records[job_id] = record


class _RunningJob:
    """One job: the spawned training process and the thread that follows its messages."""

    def __init__(self, runner: JobRunner, record: dict, spec: JobSpec) -> None:
        self.runner = runner
        self.record = record
        self.spec = spec
        context = multiprocessing.get_context("spawn")
        self.messages = context.Queue()
        self.cancelled = context.Event()
        self.process = context.Process(target=run_training_process,
                                       args=(spec, self.messages, self.cancelled, os.getpid()),
                                       name=f"finetune-{record['job_id']}", daemon=True)
        self.thread = threading.Thread(target=self._follow, name=f"finetune-follow-{record['job_id']}",
                                       daemon=True)

    def start(self) -> None:
        self.thread.start()

    def cancel(self) -> None:
        self.cancelled.set()

    def join(self, timeout: float) -> None:
        self.thread.join(timeout)

    def _follow(self) -> None:
        record = self.record
        if self.cancelled.is_set():
            self.runner.finish(record, "cancelled")
            return
        try:
            self.process.start()
        except Exception as error:  # a job that cannot start is a failed job, not a crashed service
            self.runner.finish(record, "failed", error=f"could not start the training process: {error}")
            return
        self.runner.update(record, status="running", started_at=_now())
        outcome = self._drain()
        self.process.join(CANCEL_GRACE_S)
        if self.process.is_alive():
            self.process.terminate()
            self.process.join(CANCEL_GRACE_S)
        self._conclude(outcome)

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
                self.runner.update(self.record, persist=persist,
                                   progress={"step": message["step"], "total": message["total"]},
                                   loss=self.record["loss"] + [_finite_or_none(message["loss"])])
            elif kind == "validation":
                self.runner.update(self.record, validation=message["validation"])

    def _conclude(self, outcome: dict | None) -> None:
        record = self.record
        if outcome is None:
            self.runner.finish(record, "failed",
                               error=f"the training process exited with code {self.process.exitcode}")
            return
        status = outcome["status"]
        if status == "succeeded":
            version = outcome["version"]
            try:
                note = self.runner.on_candidate(version, self.spec.base_version)
            except Exception as error:
                self.runner.finish(record, "failed", model_version=version,
                                   error=f"candidate {version} was published but could not be activated: {error}")
                return
            self.runner.finish(record, "succeeded", model_version=version, error=note)
        else:
            self.runner.finish(record, status, error=outcome.get("error"))


def run_training_process(spec: JobSpec, messages, cancelled, parent_pid: int) -> None:
    """Entry point of the spawned child: fine-tune, compare on the held-out part, maybe publish."""
    try:
        messages.put(_fine_tune(spec, messages, cancelled, parent_pid))
    except Exception as error:  # report, then exit; the parent turns it into a failed job
        messages.put({"kind": "done", "status": "failed", "error": f"{type(error).__name__}: {error}"})


class _Report(Callback):
    """Sends each step's loss to the server; stops on cancel or when the server is gone."""

    def __init__(self, messages, cancelled, parent_pid: int) -> None:
        self.messages = messages
        self.cancelled = cancelled
        self.parent_pid = parent_pid

    def on_step(self, step: int, total: int, loss: float) -> None:
        self.messages.put({"kind": "step", "step": step, "total": total, "loss": loss})

    def should_stop(self) -> bool:
        # An orphaned child (the service was killed) stops instead of training on.
        return self.cancelled.is_set() or os.getppid() != self.parent_pid


def _fine_tune(spec: JobSpec, messages, cancelled, parent_pid: int) -> dict:
    torch.set_num_threads(spec.threads)
    os.nice(spec.niceness)
    report = _Report(messages, cancelled, parent_pid)
    store = ModelStore(Path(spec.store_root))
    base = store.load(spec.base_version)
    candidate = copy.deepcopy(base.model)
    config = TrainConfig(steps=spec.steps, learning_rate=spec.learning_rate,
                         batch_size=min(32, len(spec.train)), seed=spec.seed,
                         eval_every=max(1, spec.steps // 5), threads=spec.threads, eval_pipeline=DEFAULT_PIPELINE)
    result = fit(candidate, spec.train, config, validation=spec.held_out, callbacks=[report])
    if report.should_stop():
        return {"kind": "done", "status": "cancelled"}
    candidate.load_state_dict(result.best_state)
    validation = {"active": mean_delay(base.model, spec.held_out, DEFAULT_PIPELINE),
                  "candidate": mean_delay(candidate, spec.held_out, DEFAULT_PIPELINE)}
    if not math.isfinite(validation["candidate"]):
        # JSON has no NaN or Infinity: a diverged candidate is reported as null with the reason.
        messages.put({"kind": "validation", "validation": {**validation, "candidate": None}})
        return {"kind": "done", "status": "rejected",
                "error": f"the candidate's held-out mean delay is {validation['candidate']} (training diverged)"}
    messages.put({"kind": "validation", "validation": validation})
    if report.should_stop():
        return {"kind": "done", "status": "cancelled"}
    if not validation["candidate"] <= validation["active"]:
        return {"kind": "done", "status": "rejected"}
    return {"kind": "done", "status": "succeeded",
            "version": _publish(store, candidate, spec, validation, result.best_metrics.get("step"))}


def _publish(store: ModelStore, candidate: LOGNN, spec: JobSpec, validation: dict, best_step: int | None) -> str:
    """Publish (not activate: the server does that) with the validation figures in the manifest."""
    metrics = {"held_out_mean_delay": validation["candidate"],
               "parent_held_out_mean_delay": validation["active"],
               "held_out_pipeline": DEFAULT_PIPELINE, "best_step": best_step}
    training_data = {**spec.data, "source": "fine-tune", "steps": spec.steps,
                     "learning_rate": spec.learning_rate, "seed": spec.seed}
    candidate.eval()
    return store.publish(candidate, parent=spec.base_version, training_data=training_data,
                         metrics=metrics, activate=False)
