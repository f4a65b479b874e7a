"""The fine-tune job's child process: run the recipe, report over a queue, publish on acceptance.

It publishes into the model store (not activated: the parent activates it). It stops without
publishing when the job is cancelled or when its parent, the service, is gone.
"""

from __future__ import annotations

import os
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


def run_training_process(spec: JobSpec, messages: Any, cancelled: Any, parent_pid: int) -> None:
    """Entry point of the spawned child: fine-tune, compare on the held-out part, maybe publish."""
    try:
        messages.put(_fine_tune(spec, messages, cancelled, parent_pid))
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
        # An orphaned child (the service was killed) stops instead of training on.
        return bool(self.cancelled.is_set()) or os.getppid() != self.parent_pid


def _fine_tune(spec: JobSpec, messages: Any, cancelled: Any, parent_pid: int) -> dict:
    torch.set_num_threads(spec.threads)
    os.nice(spec.niceness)
    report = _Report(messages, cancelled, parent_pid)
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
