"""Nothing left behind (docs/RELIABILITY.md): a ``kill -9`` of the server leaves no process
alive, job records agree with the store after a crash, and an accepted cancel ends ``cancelled``."""

from __future__ import annotations

import json
import os
import signal
import time
from dataclasses import replace
from pathlib import Path

import pytest

from service.core.training import PublishGate
from service.jobs import JobFinished, JobRunner
from service.jobs.reconcile import published_by_job
from tests.conftest import fill_store, publish_fresh, wait_until
from tests.service.jobs.test_runner import spec_for

from .app import start_live
from .soundness import base_cell

# How soon every child must be gone after its parent's kill -9.
ORPHAN_DEADLINE_S = 5.0


def descendants(pid: int) -> set[int]:
    """Every process below ``pid`` (Linux /proc)."""
    parents: dict[int, int] = {}
    for entry in filter(str.isdigit, os.listdir("/proc")):
        try:
            parents[int(entry)] = int(Path(f"/proc/{entry}/stat").read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, ValueError):
            continue
    found, frontier = set(), {pid}
    while frontier:
        frontier = {child for child, parent in parents.items() if parent in frontier} - found
        found |= frontier
    return found


def alive(pid: int) -> bool:
    """Running (a zombie waiting for a reaper that may never come, in a container, is gone)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.live  # a real server, its solver processes and a job's training process
def test_a_server_killed_with_sigkill_leaves_no_process_behind(tmp_path):
    root = tmp_path / "model_store"
    fill_store(root)
    settings = {"LOGNN_SOLVER_PRESTART": "true", "LOGNN_FINETUNE_MIN_HELD_OUT": "1"}
    # Four solver processes start and warm up before the server is ready: slow on a busy machine.
    live = start_live(root, tmp_path / "server.log", settings, ready_timeout_s=240)
    try:
        with live.client() as http:
            cells = [base_cell(tasks=(0.5 + 0.1 * k, 0.7)) for k in range(6)]
            job = http.post("/finetune", json={"scenarios": cells, "steps": 5000, "use_recent_traffic": False}).json()
            wait_until(
                lambda: http.get(job["status_url"]).json()["progress"]["step"] >= 1, 120, "the job to start training"
            )
        children = descendants(live.process.pid)
        # Four solver processes (local-search 2, lognn-refine 1, ga 1), the resource tracker
        # and the job's training process.
        assert len(children) >= 6, children
        live.process.send_signal(signal.SIGKILL)
        live.process.wait()
        killed_at = time.monotonic()
        wait_until(
            lambda: not [pid for pid in children if alive(pid)],
            ORPHAN_DEADLINE_S,
            lambda: f"the server's children to exit; alive: {[pid for pid in children if alive(pid)]}",
        )
        print(f"{len(children)} children, all gone {time.monotonic() - killed_at:.2f} s after kill -9")
    finally:
        live.stop()
        for pid in descendants(live.process.pid):
            os.kill(pid, signal.SIGKILL)


def test_a_version_published_after_a_crash_is_named_by_its_job_record(model_store_copy, tmp_path):
    """The child finished its publish after the service died: the job's record, left
    ``running`` (or already marked ``failed`` as lost), names the version at the next start."""
    jobs = tmp_path / "jobs"
    jobs.mkdir()
    template = {
        "progress": {"step": 3, "total": 10},
        "loss": [1.0],
        "base_version": "1",
        "data": {},
        "created_at": "t",
        "started_at": "t",
    }
    records = {
        "a1": {**template, "job_id": "a1", "status": "running"},
        "b2": {
            **template,
            "job_id": "b2",
            "status": "failed",
            "error": "lost: the service stopped",
            "finished_at": "t",
        },
        "c3": {**template, "job_id": "c3", "status": "running"},
    }
    for job_id, record in records.items():
        (jobs / f"{job_id}.json").write_text(json.dumps(record))
    versions = {
        job_id: publish_fresh(
            model_store_copy, parent="1", training_data={"source": "fine-tune", "job_id": job_id}, metrics={}
        )
        for job_id in ("a1", "b2")
    }
    runner = JobRunner(jobs, on_candidate=lambda version, base: None, published=published_by_job(model_store_copy))
    for job_id, version in versions.items():
        record = runner.get(job_id)
        assert (record.status, record.model_version) == ("succeeded", version)
        assert "after the service stopped" in (record.error or "")
        assert json.loads((jobs / f"{job_id}.json").read_text())["model_version"] == version
    lost = runner.get("c3")
    assert (lost.status, lost.model_version) == ("failed", None)


@pytest.mark.live  # jobs' training processes
def test_a_cancel_accepted_after_the_gate_rejected_ends_cancelled(model_store_copy, tmp_path):
    """The window the outside run found: the gate has rejected (the record shows its figures)
    but the job has not ended; a DELETE then is accepted, and the job must end cancelled."""
    runner = JobRunner(tmp_path / "jobs", on_candidate=lambda version, base: pytest.fail("nothing to publish"))
    # More held-out cells than the job has: the gate rejects at once, without training.
    spec = replace(spec_for(model_store_copy, steps=5), gate=PublishGate(min_held_out=100))
    record = runner.submit(spec)
    wait_until(
        lambda: runner.get(record.job_id).validation.decision is not None or runner.get(record.job_id).finished,
        120,
        "the gate's decision",
    )
    try:
        runner.cancel(record.job_id)
    except JobFinished:
        pytest.skip("the job ended before the cancel reached it; the window was missed")
    ended = runner.wait(record.job_id, timeout=60)
    assert ended.status == "cancelled", ended
    assert ended.validation.decision == "rejected"  # the gate's figures are kept
    assert model_store_copy.version_ids() == ["1"]
