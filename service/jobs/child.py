"""The fine-tune job's child process: run the recipe, report over a queue, publish on acceptance.

It publishes into the model store (not activated: the parent activates it). It stops without
publishing when the job is cancelled or when its parent, the service, is gone. Publishing is
one guarded step (:class:`PublishGuard`): under a lock shared with the parent, the child checks
for a cancel and for its parent at the last moment and marks the job committed; a cancel that
finds the job committed is refused, so a job whose cancel was accepted never publishes.
"""

from __future__ import annotations

import dataclasses
import os
import pickle
import subprocess
import sys
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import timedelta
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist

from service.core.model import LOGNN
from service.core.problem import Scenario
from service.core.training import (
    DEFAULT_RECIPE,
    Callback,
    FineTuneOutcome,
    PublishGate,
    fine_tune,
    fine_tune_config,
    trained_families,
)
from service.core.training.distributed import ProcessGroup, World
from service.infra import lifeline
from service.infra.storage import open_store, publish_model, reference_set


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
    # Data-parallel processes of the training (LOGNN_FINETUNE_PROCESSES): this child is rank 0,
    # the others are helper subprocesses (:func:`_data_parallel`).
    processes: int = 1
    # The job's record id (set by the runner), named in the published version's manifest.
    job_id: str = ""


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


def training_process_main(spec: JobSpec, messages: Any, guard: PublishGuard, parent_pid: int) -> None:
    """Entry point of the spawned child: tied to its parent (:mod:`service.infra.lifeline`),
    then :func:`run_training_process`."""
    lifeline.install(parent_pid)
    run_training_process(spec, messages, guard, parent_pid)


def run_training_process(spec: JobSpec, messages: Any, guard: PublishGuard, parent_pid: int) -> None:
    """Fine-tune, compare on the held-out part, maybe publish; reports go to ``messages``."""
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
    with _data_parallel(spec) as group:
        outcome = _train(spec, [report], group)
    # The gate's figures go first: a cancelled job's record keeps them too.
    messages.put({"kind": "validation", "validation": outcome.report.as_record()})
    if report.should_stop():
        return {"kind": "done", "status": "cancelled"}
    if not outcome.accepted:
        return {"kind": "done", "status": "rejected", "error": outcome.report.reason}
    if not guard.commit(report.parent_alive):
        return {"kind": "done", "status": "cancelled"}
    # Committed while the parent lived: an orphan finishes the publish (its job's record is
    # reconciled with the store at the next start, service.jobs.reconcile) before it exits.
    with lifeline.finishing():
        version = _publish(spec, outcome)
    return {"kind": "done", "status": "succeeded", "version": version}


def _train(spec: JobSpec, callbacks: list[Callback], group: ProcessGroup | None) -> FineTuneOutcome:
    """The recipe on one rank (every rank of ``group`` runs this alike and gets the same outcome)."""
    store = open_store(Path(spec.store_root))
    base = store.load(spec.base_version)
    if not isinstance(base.model, LOGNN):
        raise TypeError(f"model version {spec.base_version} is not a LOGNN")
    config = fine_tune_config(
        seed=spec.seed,
        threads=spec.threads,
        train_count=len(spec.train),
        recipe=dataclasses.replace(DEFAULT_RECIPE, steps=spec.steps, learning_rate=spec.learning_rate),
        replay_families=trained_families(base.manifest.get("training_data") or {}),
    )
    return fine_tune(
        base.model,
        spec.train,
        spec.held_out,
        config,
        callbacks=callbacks,
        reference=reference_set(Path(spec.store_root)),
        gate=spec.gate,
        group=group,
    )


# The helper ranks import this source tree, installed or not.
SOURCE_ROOT = str(Path(__file__).resolve().parent.parent.parent)
# Seconds the helpers get to finish after rank 0 is done, before they are killed.
HELPER_GRACE_S = 30.0
# How long a rank waits for the others at the rendezvous or in a collective: a helper that
# never starts (or dies) fails the job after this instead of hanging it.
COLLECTIVE_TIMEOUT = timedelta(seconds=300)


@contextmanager
def _data_parallel(spec: JobSpec) -> Iterator[ProcessGroup | None]:
    """None for one process. For K > 1: start K - 1 helper ranks (``python -m
    service.jobs.child``: subprocesses, since this daemonic child may not start multiprocessing
    children), join them in a gloo group over loopback (a file rendezvous in a private
    directory, so no port is raced for) and yield rank 0's :class:`ProcessGroup`."""
    if spec.processes <= 1:
        yield None
        return
    with tempfile.TemporaryDirectory(prefix="lognn-finetune-") as scratch:
        spec_file = Path(scratch) / "spec.pickle"
        spec_file.write_bytes(pickle.dumps(spec))  # our own data, in a directory only we write
        init = f"file://{scratch}/rendezvous"
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [SOURCE_ROOT, os.environ.get("PYTHONPATH")])))
        if sys.platform.startswith("linux"):  # the ranks talk over loopback only
            env.setdefault("GLOO_SOCKET_IFNAME", "lo")
            os.environ.setdefault("GLOO_SOCKET_IFNAME", "lo")
        helpers = [
            subprocess.Popen(
                [sys.executable, "-m", "service.jobs.child", str(spec_file), str(rank), init, str(os.getpid())], env=env
            )
            for rank in range(1, spec.processes)
        ]
        try:
            dist.init_process_group(
                "gloo", init_method=init, rank=0, world_size=spec.processes, timeout=COLLECTIVE_TIMEOUT
            )
            try:
                yield ProcessGroup(World(0, spec.processes))
            finally:
                dist.destroy_process_group()
        finally:
            for helper in helpers:
                try:
                    helper.wait(HELPER_GRACE_S)
                except subprocess.TimeoutExpired:
                    helper.kill()
                    helper.wait()


class _FollowRankZero(Callback):
    """A helper rank stops when rank 0, its parent, is gone (rank 0's own stop reaches it
    through :func:`fit`'s agreement on stopping)."""

    def __init__(self, parent_pid: int) -> None:
        self.parent_pid = parent_pid

    def should_stop(self) -> bool:
        return os.getppid() != self.parent_pid


def run_helper_rank(spec_file: Path, rank: int, init: str, parent_pid: int) -> None:
    """A helper rank: the same recipe as rank 0, without reports or publishing."""
    lifeline.install(parent_pid)
    spec: JobSpec = pickle.loads(spec_file.read_bytes())
    torch.set_num_threads(spec.threads)
    os.nice(spec.niceness)
    dist.init_process_group("gloo", init_method=init, rank=rank, world_size=spec.processes, timeout=COLLECTIVE_TIMEOUT)
    try:
        _train(spec, [_FollowRankZero(parent_pid)], ProcessGroup(World(rank, spec.processes)))
    finally:
        dist.destroy_process_group()


def _publish(spec: JobSpec, outcome: FineTuneOutcome) -> str:
    training_data = {
        **spec.data,
        "source": "fine-tune",
        "job_id": spec.job_id,
        "steps": spec.steps,
        "learning_rate": spec.learning_rate,
        "seed": spec.seed,
        # What this version knows, so a fine-tune of it replays the same mix.
        "families": dict(outcome.families),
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


if __name__ == "__main__":
    run_helper_rank(Path(sys.argv[1]), int(sys.argv[2]), sys.argv[3], int(sys.argv[4]))
