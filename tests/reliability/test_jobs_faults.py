"""Fault injection on fine-tune jobs: cancel races, a dying parent, a read-only store, shutdown.

The targets of docs/RELIABILITY.md ("Job lifecycle faults"): a job whose cancel was accepted
never publishes or activates (0 of 20 races), an orphaned child publishes nothing, a store
that cannot be written gives a 503 and no phantom job, and a job interrupted by shutdown is
recorded ``failed``.
"""

from __future__ import annotations

import errno
import multiprocessing
import queue
import random
import threading
import time

import pytest

from service.jobs import JobFinished, JobRunner, StoreUnwritable
from service.jobs.child import PublishGuard, run_training_process
from tests.service.jobs.test_runner import spec_for

CANCEL_RACES = 20


def _read_only(*args, **kwargs):
    raise OSError(errno.EROFS, "Read-only file system")


def test_exactly_one_of_commit_and_cancel_wins_every_race():
    context = multiprocessing.get_context("spawn")
    for attempt in range(200):
        guard = PublishGuard(context)
        delays = random.Random(attempt).uniform(0, 1e-3), random.Random(-attempt).uniform(0, 1e-3)
        outcome: dict[str, bool] = {}

        def commit(delay: float = delays[0], guard: PublishGuard = guard, outcome: dict = outcome) -> None:
            time.sleep(delay)
            outcome["committed"] = guard.commit(lambda: True)

        thread = threading.Thread(target=commit)
        thread.start()
        time.sleep(delays[1])
        outcome["cancelled"] = guard.cancel(timeout=5)
        thread.join()
        assert outcome["committed"] != outcome["cancelled"], outcome
        assert guard.committed == outcome["committed"]
        assert guard.cancelled.is_set() == outcome["cancelled"]


def test_a_child_whose_parent_is_gone_publishes_nothing(model_store_copy):
    messages: queue.Queue = queue.Queue()
    guard = PublishGuard(multiprocessing.get_context("spawn"))
    # A parent pid that is not this process's parent: the child sees itself orphaned.
    run_training_process(spec_for(model_store_copy, steps=50), messages, guard, parent_pid=-1)
    final = [message for message in list(messages.queue) if message["kind"] == "done"]
    assert final == [{"kind": "done", "status": "cancelled"}]
    assert not guard.committed
    assert model_store_copy.version_ids() == ["1"]


def test_a_store_that_cannot_be_written_makes_no_job(model_store_copy, tmp_path, monkeypatch):
    runner = JobRunner(tmp_path / "jobs", on_candidate=lambda version, base: pytest.fail("no job may run"))
    monkeypatch.setattr("service.jobs.runner.atomic_write", _read_only)
    with pytest.raises(StoreUnwritable, match="Read-only file system"):
        runner.submit(spec_for(model_store_copy, steps=5))
    assert not runner.busy()
    assert not (tmp_path / "jobs").exists() or list((tmp_path / "jobs").iterdir()) == []


@pytest.mark.live  # jobs' training processes
@pytest.mark.slow
def test_no_accepted_cancel_ever_publishes(model_store_copy, tmp_path):
    """20 jobs, each cancelled at a random moment around its validation and publish; a job
    whose DELETE was accepted ends cancelled with nothing published, one whose DELETE was
    refused had committed and publishes."""
    published: list[str] = []
    runner = JobRunner(tmp_path / "jobs", on_candidate=lambda version, base: published.append(version))
    outcomes = {"accepted": 0, "refused": 0}
    for race in range(CANCEL_RACES):
        before = set(model_store_copy.version_ids())
        record = runner.submit(spec_for(model_store_copy, steps=8, learning_rate=1e-4))
        while runner.get(record.job_id).progress.step < 8 and not runner.get(record.job_id).finished:
            time.sleep(0.005)
        time.sleep(random.Random(race).uniform(0, 0.4))
        try:
            runner.cancel(record.job_id)
            accepted = True
        except JobFinished:
            accepted = False
        ended = runner.wait(record.job_id, timeout=120)
        new_versions = set(model_store_copy.version_ids()) - before
        if accepted:
            outcomes["accepted"] += 1
            # Even a job the gate had already rejected ends cancelled; nothing is published.
            assert ended.status == "cancelled", ended
            assert new_versions == set(), (race, ended)
        else:
            outcomes["refused"] += 1
            assert ended.status in ("succeeded", "rejected", "failed"), ended
            assert len(new_versions) == (1 if ended.status == "succeeded" else 0)
    assert sum(outcomes.values()) == CANCEL_RACES
    assert outcomes["accepted"] > 0, outcomes  # the races did reach the job before it ended


@pytest.mark.live  # a job's training process
@pytest.mark.slow
def test_a_job_interrupted_by_shutdown_is_recorded_failed(model_store_copy, tmp_path):
    runner = JobRunner(tmp_path / "jobs", on_candidate=lambda version, base: pytest.fail("nothing to publish"))
    record = runner.submit(spec_for(model_store_copy, steps=5000))
    deadline = time.monotonic() + 60
    while runner.get(record.job_id).progress.step < 1:
        assert time.monotonic() < deadline, "the job did not start training"
        time.sleep(0.05)
    runner.shutdown()
    ended = runner.get(record.job_id)
    assert ended.status == "failed"
    assert ended.error == "interrupted: the service shut down while the job ran"
    assert model_store_copy.version_ids() == ["1"]
