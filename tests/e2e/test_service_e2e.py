"""The real thing: ``lognn serve`` in a subprocess on a free loopback port, driven over HTTP."""

import time

from model_store.store import WEIGHTS_FILE
from tests.service.api.payloads import dense_body, sparse_from_dense

ADMIN = {"Authorization": "Bearer admin-token"}
API = {"Authorization": "Bearer api-token"}
TOKENS = {"LOGNN_API_TOKEN": "api-token", "LOGNN_ADMIN_TOKEN": "admin-token"}
FINAL = ("succeeded", "rejected", "failed", "cancelled")


def follow_job(client, url: str, timeout: float = 60) -> tuple[dict, list]:
    """Poll the job, calling /allocate between polls; returns the final record and the answers."""
    answers, deadline = [], time.monotonic() + timeout
    while time.monotonic() < deadline:
        record = client.get(url, headers=ADMIN).json()
        answers.append(client.post("/allocate", json=dense_body(12, 4, seed=len(answers)), headers=API))
        if record["status"] in FINAL:
            return record, answers
        time.sleep(0.05)
    raise TimeoutError(f"job {url} still {record['status']}")


def test_fine_tune_lifecycle_restart_and_corruption(model_store_copy, start_service):
    store = model_store_copy
    server = start_service(store.root, **TOKENS)
    with server.client() as client:
        # Tokens are enforced on the live server.
        assert client.post("/allocate", json=dense_body(4, 2)).status_code == 401
        assert client.post("/finetune", json={}, headers=API).status_code == 403

        # Dense and sparse give the same answer over the wire.
        dense = dense_body(10, 3, seed=9)
        one = client.post("/allocate", json=dense, headers=API).json()
        two = client.post("/allocate", json=sparse_from_dense(dense), headers=API).json()
        assert {k: v for k, v in one.items() if k != "inference_ms"} == \
            {k: v for k, v in two.items() if k != "inference_ms"}

        # A promoted candidate: trained on the body and on recent traffic, /allocate answers throughout.
        scenarios = [dense_body(12, 4, seed=100 + k) for k in range(6)]
        started = client.post("/finetune", json={"scenarios": scenarios, "steps": 10, "learning_rate": 1e-3},
                              headers=ADMIN)
        assert started.status_code == 202, started.text
        url = started.json()["status_url"]
        assert client.post("/finetune", json={"scenarios": scenarios}, headers=ADMIN).status_code == 409
        record, answers = follow_job(client, url)
        assert record["status"] == "succeeded", record
        assert all(answer.status_code == 200 for answer in answers)
        assert {answer.headers["X-Model-Version"] for answer in answers} <= {"1", "2"}
        assert record["model_version"] == "2" and record["progress"] == {"step": 10, "total": 10}
        assert len(record["loss"]) == 10
        assert record["validation"]["candidate"] <= record["validation"]["active"]
        assert record["data"]["from_body"] == 6 and record["data"]["from_recent_traffic"] >= 2
        after = client.post("/allocate", json=dense, headers=API)
        assert after.headers["X-Model-Version"] == after.json()["model_version"] == "2"
        listing = client.get("/models").json()
        assert listing["active"] == "2"
        assert [v for v in listing["versions"] if v["version"] == "2"][0]["lineage"] == ["2", "1"]

        # A candidate trained with a learning rate so large that it diverges is rejected.
        # (Body scenarios only: recent traffic now depends on how often the loop above polled.)
        diverging = client.post("/finetune", json={"scenarios": scenarios, "use_recent_traffic": False, "steps": 3,
                                                   "learning_rate": 10.0}, headers=ADMIN).json()
        rejected, answers = follow_job(client, diverging["status_url"])
        assert rejected["status"] == "rejected", rejected
        assert rejected["validation"]["candidate"] > rejected["validation"]["active"]
        assert rejected["model_version"] is None
        assert all(answer.headers["X-Model-Version"] == "2" for answer in answers)
        assert store.version_ids() == ["1", "2"]

        # DELETE cancels a running job; nothing is published.
        long_job = client.post("/finetune", json={"scenarios": scenarios, "steps": 5000}, headers=ADMIN).json()
        assert client.delete(long_job["status_url"], headers=ADMIN).status_code == 200
        cancelled, _ = follow_job(client, long_job["status_url"])
        assert cancelled["status"] == "cancelled"
        assert client.delete(long_job["status_url"], headers=ADMIN).status_code == 409
        assert client.get("/finetune/unknown", headers=ADMIN).status_code == 404
        assert store.version_ids() == ["1", "2"]
    server.stop()

    # A restart keeps the active version and the job records.
    server = start_service(store.root, **TOKENS)
    with server.client() as client:
        assert client.get("/readyz").json()["model_version"] == "2"
        assert client.get(url, headers=ADMIN).json()["status"] == "succeeded"
        assert client.get(diverging["status_url"], headers=ADMIN).json()["status"] == "rejected"
    server.stop()

    # Corrupt weights in the active version: the store refuses it and the service falls back to 1.
    weights = store.versions_dir / "2" / WEIGHTS_FILE
    weights.write_bytes(weights.read_bytes()[:-64])
    server = start_service(store.root, **TOKENS)
    with server.client() as client:
        answer = client.post("/allocate", json=dense_body(4, 2), headers=API)
        assert answer.status_code == 200 and answer.headers["X-Model-Version"] == "1"
        listing = client.get("/models").json()
        assert listing["active"] == "2" and listing["serving"] == "1"
    assert "active model version 2 refused" in server.log()
    assert '"request_id"' in server.log()

