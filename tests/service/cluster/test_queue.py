"""The store's queue as replicas use it: one job queued or running in the whole cluster,
records any replica reads, cancel markers, and specs that travel as tensors only."""

import threading

import pytest
import torch

from service.cluster.queue import StoreJobs, enqueue_activation, load_spec, pending, pending_finetunes
from service.core.data import paper_scenario
from service.core.training import PublishGate
from service.jobs import JobConflict, JobFinished, JobSpec, UnknownJob


def spec(steps: int = 5) -> JobSpec:
    generator = torch.Generator().manual_seed(3)
    scenarios = [paper_scenario(9, 3, generator) for _ in range(6)]
    return JobSpec("elsewhere", "1", scenarios[:4], scenarios[4:], steps, 1e-3, 7, 1, {"from_body": 6}, 19,
                   PublishGate(min_held_out=2, margin=0.0, tolerance=10.0))  # fmt: skip


def test_racing_replicas_enqueue_exactly_one_job(tmp_path):
    outcomes: list[str] = []
    barrier = threading.Barrier(4)

    def submit() -> None:
        barrier.wait()
        try:
            StoreJobs(tmp_path).submit(spec())
            outcomes.append("queued")
        except JobConflict:
            outcomes.append("conflict")

    threads = [threading.Thread(target=submit) for _ in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert sorted(outcomes) == ["conflict"] * 3 + ["queued"]
    assert len(pending_finetunes(tmp_path)) == 1 and StoreJobs(tmp_path).busy()


def test_any_replica_reads_the_record_and_cancel_leaves_a_marker(tmp_path):
    record = StoreJobs(tmp_path).submit(spec())
    other = StoreJobs(tmp_path)
    assert other.get(record.job_id).status == "queued"
    assert other.cancel(record.job_id).job_id == record.job_id
    assert (tmp_path / "jobs" / f"{record.job_id}.cancel").is_file()
    for unknown in ("0123456789abcdef", "../../etc/passwd", "x"):
        with pytest.raises(UnknownJob):
            other.get(unknown)
    finished = record.model_copy(update={"status": "rejected"})
    (tmp_path / "jobs" / f"{record.job_id}.json").write_text(finished.model_dump_json())
    with pytest.raises(JobFinished):
        other.cancel(record.job_id)


def test_a_spec_round_trips_through_its_request_files(tmp_path):
    original = spec(steps=11)
    record = StoreJobs(tmp_path).submit(original)
    [request] = pending(tmp_path)
    assert request.kind == "finetune" and request.key == record.job_id and request.cells_path.is_file()
    torch.load(request.cells_path, weights_only=True)  # tensors only
    loaded = load_spec(request, tmp_path, threads=2, niceness=5)
    assert (loaded.store_root, loaded.threads, loaded.niceness) == (str(tmp_path), 2, 5)
    assert (loaded.steps, loaded.learning_rate, loaded.seed, loaded.gate) == (11, 1e-3, 7, original.gate)
    assert [cell.gain.tolist() for cell in loaded.train] == [cell.gain.tolist() for cell in original.train]
    assert len(loaded.held_out) == 2


def test_requests_come_oldest_first_and_removal_takes_the_cells(tmp_path):
    first = enqueue_activation(tmp_path, "3")
    StoreJobs(tmp_path).submit(spec())
    enqueue_activation(tmp_path, "4")
    (tmp_path / "queue" / ".x.json.123.abc.tmp").write_text("{")  # a temporary: never read
    kinds = [(request.kind, request.key) for request in pending(tmp_path)]
    assert kinds[0] == ("activate", "3") and kinds[1][0] == "finetune" and kinds[2] == ("activate", "4")
    first.remove()
    job = pending_finetunes(tmp_path)[0]
    job.remove()
    assert not job.cells_path.exists() and [r.key for r in pending(tmp_path)] == ["4"]
