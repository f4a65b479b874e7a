"""Real processes over one store: replicas (``lognn serve``, role replica) and trainers
(``lognn trainer``) on free loopback ports. Propagation of an activation, a single writer
(a second trainer waits as a standby and takes over), job records seen from every replica."""

import time

import httpx
import pytest

from service.cluster.lease import read_heartbeat
from service.cluster.local import LocalCluster
from tests.service.cluster.live import GATE, JOB, SETTINGS, final_record, version_of, wait_for


@pytest.mark.live  # trainers and replicas
@pytest.mark.slow  # a live end-to-end run of 12-33 s: make test-all and CI run it
def test_replicas_follow_one_writer_and_share_job_records(model_store_copy, random_second, tmp_path):
    # GATE: JOB's six cells would hold out fewer than the default gate's minimum (a 422 up front).
    with LocalCluster(model_store_copy.root, {**SETTINGS, **GATE}, log_dir=tmp_path / "logs") as cluster:
        first = cluster.start_trainer("trainer-a")
        assert wait_for(lambda: read_heartbeat(model_store_copy.root) is not None, 60)
        cluster.start_trainer("trainer-b")  # a standby: the lease is taken
        one, two = cluster.add_replicas(2)
        assert read_heartbeat(model_store_copy.root).pid == first.pid

        # An activation through one replica is served by both within the bound.
        started = time.monotonic()
        answer = httpx.post(f"{one}/models/{random_second}/activate", timeout=30)
        assert answer.status_code == 200, answer.text
        assert wait_for(lambda: version_of(two) == random_second, 5)
        assert time.monotonic() - started < 5
        assert version_of(one) == random_second

        # A job queued through one replica: the other refuses a second and reads the same record.
        queued = httpx.post(f"{one}/finetune", json={**JOB, "steps": 5000}, timeout=30)
        assert queued.status_code == 202, queued.text
        path = queued.json()["status_url"]
        assert httpx.post(f"{two}/finetune", json=JOB, timeout=30).status_code == 409
        assert httpx.get(f"{two}{path}", timeout=30).json()["job_id"] == queued.json()["job_id"]
        assert httpx.delete(f"{two}{path}", timeout=30).status_code == 200
        cancelled = final_record(f"{one}{path}")
        assert cancelled["status"] == "cancelled"
        assert httpx.get(f"{two}{path}", timeout=30).json() == cancelled
        assert model_store_copy.version_ids() == ["1", random_second]

        # The writer dies: the standby takes the lease and carries out the next activation.
        cluster.kill("trainer-a")
        assert wait_for(lambda: (read_heartbeat(model_store_copy.root) or first).pid != first.pid, 20)
        assert httpx.post(f"{two}/models/1/activate", timeout=30).status_code == 200
        assert wait_for(lambda: version_of(one) == "1", 5)
