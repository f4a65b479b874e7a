"""The replica role in one process: replicas (TestClient apps) and the writer (a thread) over
one store. The multi-process version of the same is tests/service/cluster/test_cluster.py."""

import logging
import threading

import pytest
import torch

from model_store.store import WEIGHTS_FILE
from service.cluster.queue import pending
from service.cluster.writer import Writer
from service.infra.settings import Settings
from tests.conftest import publish_fresh
from tests.service.api.payloads import dense_body
from tests.service.cluster.live import wait_for

REPLICA = {"role": "replica", "watch_interval_s": 0.1, "writer_wait_s": 20.0}


@pytest.fixture
def writer(model_store_copy):
    """``lognn trainer``'s loop on a thread over the test store, stopped at teardown."""
    stop = threading.Event()
    settings = Settings(model_store=model_store_copy.root, finetune_threads=1)
    loop = Writer(settings)
    thread = threading.Thread(target=loop.run, args=(stop,), daemon=True)
    thread.start()
    assert wait_for(lambda: loop.jobs is not None, 20)
    yield loop
    stop.set()
    thread.join(30)


class Refusals(logging.Handler):
    """The messages of the service's log records (the watcher logs a refused version)."""

    def __init__(self) -> None:
        super().__init__()
        self.messages: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.messages.append(record.getMessage())


def version_of(client) -> str:
    return client.post("/allocate", json=dense_body(6, 2)).headers["X-Model-Version"]


def test_without_a_writer_a_replica_refuses_clearly_and_withdraws_its_request(make_client, random_second):
    replica = make_client(**{**REPLICA, "writer_wait_s": 0.3})
    answer = replica.post(f"/models/{random_second}/activate")
    assert answer.status_code == 503 and answer.json()["error"]["code"] == "no_writer"
    assert "start `lognn trainer`" in answer.json()["error"]["message"]
    assert pending(replica.app.state.settings.model_store) == []
    refused = replica.post("/finetune", json={"scenarios": [dense_body(6, 2, seed=k) for k in range(4)]})
    assert refused.status_code == 503 and "lognn trainer" in refused.json()["error"]["message"]
    # Unknown and corrupt versions are refused by the replica itself, as standalone.
    assert replica.post("/models/77/activate").status_code == 404
    assert version_of(replica) == "1"


def test_an_activation_through_one_replica_reaches_every_replica(model_store_copy, make_client, random_second, writer):
    one, two = make_client(**REPLICA, replica_id="one"), make_client(**REPLICA, replica_id="two")
    assert version_of(one) == version_of(two) == "1"
    answer = one.post(f"/models/{random_second}/activate")
    assert answer.status_code == 200, answer.text
    assert answer.json()["serving"] and version_of(one) == random_second
    assert model_store_copy.active_version() == random_second
    assert wait_for(lambda: version_of(two) == random_second, 10)
    assert two.get("/readyz").json()["model_version"] == random_second
    assert wait_for(lambda: pending(model_store_copy.root) == [], 10)  # removed just after the switch
    # And back, through the other one.
    assert two.post("/models/1/activate").status_code == 200
    assert wait_for(lambda: version_of(one) == "1", 10)


def test_the_watcher_keeps_serving_when_the_pointer_names_a_corrupt_version(
    model_store_copy, make_client, random_second
):
    standalone = make_client(watch_interval_s=0.05)
    weights = model_store_copy.versions_dir / random_second / WEIGHTS_FILE
    weights.write_bytes(weights.read_bytes()[:-64])
    refusals = Refusals()
    logging.getLogger("service").addHandler(refusals)
    try:
        (model_store_copy.root / "ACTIVE").write_text(f"{random_second}\n")  # as another process would
        # The watcher has tried the version, and said it refuses it, before this looks.
        assert wait_for(
            lambda: any(f"model version {random_second}, which is refused" in m for m in refusals.messages), 10
        )
    finally:
        logging.getLogger("service").removeHandler(refusals)
    assert version_of(standalone) == "1"
    # A good version activated elsewhere is followed, in the standalone role too.
    torch.manual_seed(2)
    third = publish_fresh(model_store_copy, parent=None, training_data={}, metrics={}, activate=True)
    assert wait_for(lambda: version_of(standalone) == third, 10)


@pytest.mark.live  # the fine-tune job's process
@pytest.mark.slow
def test_a_fine_tune_through_a_replica_runs_once_on_every_replicas_traffic(
    model_store_copy, make_client, random_second, writer
):
    gate = {"finetune_min_held_out": 2, "finetune_margin": 0.0, "finetune_reference_tolerance": 10.0}
    traffic = {"traffic_sample": 1.0, "traffic_file_cells": 2}
    one = make_client(**REPLICA, **gate, **traffic, replica_id="one")
    two = make_client(**REPLICA, **gate, **traffic, replica_id="two")
    assert one.post(f"/models/{random_second}/activate").status_code == 200  # an untrained base improves
    for k in range(3):
        for client in (one, two):
            assert client.post("/allocate", json=dense_body(12, 4, seed=200 + k)).status_code == 200
    body = {"scenarios": [dense_body(12, 4, seed=100 + k) for k in range(4)], "steps": 40, "learning_rate": 1e-2}
    started = one.post("/finetune", json=body)
    assert started.status_code == 202, started.text
    url = started.json()["status_url"]
    assert two.post("/finetune", json=body).status_code == 409  # one job in the whole cluster
    assert two.get(url).json()["status"] in ("queued", "running", "succeeded")
    assert wait_for(lambda: two.get(url).json()["status"] not in ("queued", "running"), 120)
    record = two.get(url).json()
    assert record["status"] == "succeeded", record
    # One's buffer was flushed when it built the job (2 + 1 cells); two's third cell still waits
    # in its buffer, so its one file of 2 cells is what the store holds of it.
    assert record["data"]["traffic_replicas"] == {"one": 3, "two": 2}
    assert record["data"]["from_recent_traffic"] == 5
    published = record["model_version"]
    assert model_store_copy.version_ids() == ["1", random_second, published]
    assert wait_for(lambda: version_of(one) == version_of(two) == published, 10)
    # The writer removes a finished job's request at its next poll, which may come after
    # the replicas have switched.
    assert wait_for(lambda: pending(model_store_copy.root) == [], 10)


def test_a_new_writer_settles_what_a_dead_one_left(model_store_copy):
    from service.cluster.queue import StoreJobs, read_record, write_record
    from tests.service.cluster.test_queue import spec

    root = model_store_copy.root
    jobs = StoreJobs(root)
    lost = jobs.submit(spec())
    running = read_record(root, lost.job_id).model_copy(update={"status": "running"})
    write_record(root, running)  # a writer died while it ran
    (model_store_copy.versions_dir / ".tmp-999999999-abc").mkdir()  # and while it published
    loop = Writer(Settings(model_store=root))
    loop.take_over()
    settled = read_record(root, lost.job_id)
    assert settled.status == "failed" and settled.error == "lost: the writer stopped while this job was running"
    assert pending(root) == [] and not (model_store_copy.versions_dir / ".tmp-999999999-abc").exists()
    # A queued job whose request is still there is kept, and runs under the new writer.
    waiting = jobs.submit(spec())
    again = Writer(Settings(model_store=root))
    again.take_over()
    assert read_record(root, waiting.job_id).status == "queued" and len(pending(root)) == 1
    jobs.cancel(waiting.job_id)
    again.step()  # a cancelled job that never started ends without running
    assert read_record(root, waiting.job_id).status == "cancelled" and pending(root) == []
    assert model_store_copy.version_ids() == ["1"]


def test_a_new_writer_names_the_version_a_dead_one_published(model_store_copy):
    """The job's child finished its publish after the writer died: the next writer's take-over
    records the job ``succeeded`` with that version, not ``failed`` beside it."""
    from service.cluster.queue import StoreJobs, read_record, write_record
    from tests.service.cluster.test_queue import spec

    root = model_store_copy.root
    job = StoreJobs(root).submit(spec())
    write_record(root, read_record(root, job.job_id).model_copy(update={"status": "running"}))
    version = publish_fresh(
        model_store_copy,
        parent="1",
        training_data={"source": "fine-tune", "job_id": job.job_id},
        metrics={},
        activate=False,
    )
    Writer(Settings(model_store=root)).take_over()
    settled = read_record(root, job.job_id)
    assert (settled.status, settled.model_version) == ("succeeded", version)
    assert "after the writer stopped" in (settled.error or "")
    assert pending(root) == []
