"""The fine-tune job's child process: run the recipe, report over a queue, publish on acceptance.

It publishes into the model store (not activated: the parent activates it). It stops without
publishing when the job is cancelled or when its parent, the service, is gone. Publishing is
one guarded step (:class:`PublishGuard`): under a lock shared with the parent, the child checks
for a cancel and for its parent at the last moment and marks the job committed; a cancel that
finds the job committed is refused, so a job whose cancel was accepted never publishes.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from service.core.model import LOGNN
from service.core.problem import Scenario
from service.core.training import Callback, FineTuneOutcome, PublishGate, fine_tune, fine_tune_config
from service.storage import open_store, publish_model, reference_set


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
    gate: PublishGate = PublishGate()


class PublishGuard:
    """The cancel flag, a lock and a committed flag shared by the parent and the job's child.

    The child commits (:meth:`commit`) before it publishes; the parent cancels
    (:meth:`cancel`) only while the job is not committed. Both take the lock, so exactly one
    of the two wins.
    """

    def __init__(self, context: Any) -> None:
        self.cancelled = context.Event()
        self._lock = context.Lock()
        self._committed = context.Value("b", 0, lock=False)

    def cancel(self, timeout: float) -> bool:
        """Ask the job to stop; False when it has already committed to publishing (or the
        lock could not be had within ``timeout`` seconds, which means the same)."""
        if not self._lock.acquire(timeout=timeout):
            return False
        try:
            if self._committed.value:
                return False
            self.cancelled.set()
            return True
        finally:
            self._lock.release()

    def commit(self, parent_alive: Callable[[], bool]) -> bool:
        """Commit to publishing: False when a cancel came first or the parent is gone."""
        with self._lock:
            if self.cancelled.is_set() or not parent_alive():
                return False
            self._committed.value = 1
            return True

    @property
    def committed(self) -> bool:
        return bool(self._committed.value)


def run_training_process(spec: JobSpec, messages: Any, guard: PublishGuard, parent_pid: int) -> None:
    """Entry point of the spawned child: fine-tune, compare on the held-out part, maybe publish."""
    try:
        messages.put(_fine_tune(spec, messages, guard, parent_pid))
    except Exception as error:  # report, then exit; the parent turns it into a failed job
        messages.put({"kind": "done", "status": "failed", "error": f"{type(error).__name__}: {error}"})


class _Report(Callback):
    """Sends each step's loss to the server; stops on cancel or when the server is gone."""

    def __init__(self, messages: Any, cancelled: Any, parent_pid: int) -> None:
        self.messages = messages
        self.cancelled = cancelled
        self.parent_pid = parent_pid

    def on_step(self, step: int, total: int, loss: float) -> None:
        self.messages.put({"kind": "step", "step": step, "total": total, "loss": loss})

    def should_stop(self) -> bool:
        return bool(self.cancelled.is_set()) or not self.parent_alive()

    def parent_alive(self) -> bool:
        """The service that started this process still runs: an orphaned child (the service
        was killed) is re-parented, and stops instead of training on or publishing."""
        return os.getppid() == self.parent_pid


def _fine_tune(spec: JobSpec, messages: Any, guard: PublishGuard, parent_pid: int) -> dict:
    torch.set_num_threads(spec.threads)
    os.nice(spec.niceness)
    report = _Report(messages, guard.cancelled, parent_pid)
    store = open_store(Path(spec.store_root))
    base = store.load(spec.base_version)
    if not isinstance(base.model, LOGNN):
        raise TypeError(f"model version {spec.base_version} is not a LOGNN")
    config = fine_tune_config(
        steps=spec.steps,
        learning_rate=spec.learning_rate,
        seed=spec.seed,
        threads=spec.threads,
        train_count=len(spec.train),
    )
    outcome = fine_tune(
        base.model,
        spec.train,
        spec.held_out,
        config,
        callbacks=[report],
        reference=reference_set(Path(spec.store_root)),
        gate=spec.gate,
    )
    if report.should_stop():
        return {"kind": "done", "status": "cancelled"}
    messages.put({"kind": "validation", "validation": outcome.report.as_record()})
    if report.should_stop():
        return {"kind": "done", "status": "cancelled"}
    if not outcome.accepted:
        return {"kind": "done", "status": "rejected", "error": outcome.report.reason}
    if not guard.commit(report.parent_alive):
        return {"kind": "done", "status": "cancelled"}
    return {"kind": "done", "status": "succeeded", "version": _publish(spec, outcome)}


def _publish(spec: JobSpec, outcome: FineTuneOutcome) -> str:
    training_data = {
        **spec.data,
        "source": "fine-tune",
        "steps": spec.steps,
        "learning_rate": spec.learning_rate,
        "seed": spec.seed,
    }
    metrics = {
        "parent_held_out_mean_delay": outcome.report.active,
        "best_step": outcome.best_step,
        "gate": outcome.report.as_record(),
    }
    return publish_model(
        open_store(Path(spec.store_root)),
        outcome.candidate,
        parent=spec.base_version,
        held_out=spec.held_out,
        training_data=training_data,
        metrics=metrics,
        held_out_mean_delay=outcome.report.candidate,
        activate=False,
    )
