"""The real thing: ``lognn serve`` in a subprocess on a free loopback port, driven over HTTP.

The fine-tune outcomes are constructed, not forced: a candidate trained from the good
shipped model with a learning rate so large that training diverges is worse on the
held-out scenarios and is rejected; a candidate trained from a randomly initialised
version with a sensible learning rate improves on it and is promoted. Every job trains
on fixed data with a fixed seed, so each outcome is the same on every run.
"""

import json
import time

import pytest
import torch

from model_store.store import WEIGHTS_FILE
from tests.conftest import publish_fresh
from tests.service.api.payloads import dense_body, sparse_from_dense

ADMIN = {"Authorization": "Bearer admin-token"}
API = {"Authorization": "Bearer api-token"}
SETTINGS = {
    "LOGNN_API_TOKEN": "api-token",
    "LOGNN_ADMIN_TOKEN": "admin-token",
    "LOGNN_RECENT_TRAFFIC": "4",
    # The lifecycle, not the gate, is under test here (tests/service/core/training/test_finetune.py).
    "LOGNN_FINETUNE_MIN_HELD_OUT": "2",
    "LOGNN_FINETUNE_MARGIN": "0",
    "LOGNN_FINETUNE_REFERENCE_TOLERANCE": "10",
}
FINAL = ("succeeded", "rejected", "failed", "cancelled")
# Sent while jobs run; the recent-traffic buffer (4 deep) then holds copies of it only.
TRAFFIC = dense_body(12, 4, seed=50)
SCENARIOS = [dense_body(12, 4, seed=100 + k) for k in range(6)]


def follow_job(client, url: str, timeout: float = 240) -> tuple[dict, list]:
    """Poll the job, calling /allocate between polls; returns the final record and the answers.
    The bound is generous: on a loaded 2-core machine a 3-step job and its gate took over 60 s."""
    answers, deadline = [], time.monotonic() + timeout
    while time.monotonic() < deadline:
        record = client.get(url, headers=ADMIN).json()
        answers.append(client.post("/allocate", json=TRAFFIC, headers=API))
        if record["status"] in FINAL:
            return record, answers
        time.sleep(0.05)
    raise TimeoutError(f"job {url} still {record['status']}")


def start_job(client, **body) -> str:
    response = client.post("/finetune", json={"scenarios": SCENARIOS, **body}, headers=ADMIN)
    assert response.status_code == 202, response.text
    assert response.headers["Location"] == response.json()["status_url"]
    return response.json()["status_url"]


@pytest.mark.live  # three real servers in turn
@pytest.mark.slow  # a live end-to-end run of 12-33 s: make test-all and CI run it
def test_fine_tune_lifecycle_restart_and_corruption(model_store_copy, start_service):
    store = model_store_copy
    torch.manual_seed(1)
    untrained = publish_fresh(store, parent=None, training_data={"source": "random init"}, metrics={}, activate=False)
    assert untrained == "2"
    server = start_service(store.root, **SETTINGS)
    with server.client() as client:
        assert client.post("/allocate", json=TRAFFIC).status_code == 401
        assert client.post("/finetune", json={}, headers=API).status_code == 403

        dense = dense_body(10, 3, seed=9)
        one = client.post("/allocate", json=dense, headers=API).json()
        two = client.post("/allocate", json=sparse_from_dense(dense), headers=API).json()
        assert {k: v for k, v in one.items() if k != "inference_ms"} == {
            k: v for k, v in two.items() if k != "inference_ms"
        }

        # Diverging training from the good model 1: rejected, model 1 keeps answering.
        url = start_job(client, use_recent_traffic=False, steps=3, learning_rate=10.0)
        assert client.post("/finetune", json={"scenarios": SCENARIOS}, headers=ADMIN).status_code == 409
        rejected, answers = follow_job(client, url)
        assert rejected["status"] == "rejected", rejected
        candidate = rejected["validation"]["candidate"]
        if candidate is None:
            assert "diverged" in rejected["error"]
        else:
            # Worse on the two held-out cells, or (as with version 3, a hair better on them)
            # far worse on a reference family: either way the gate says which.
            worse_held_out = candidate > rejected["validation"]["active"]
            assert worse_held_out or "regresses on the reference set" in rejected["error"], rejected["error"]
        assert rejected["model_version"] is None and rejected["data"]["from_recent_traffic"] == 0
        assert all(a.status_code == 200 and a.headers["X-Model-Version"] == "1" for a in answers)
        assert len(answers) >= 4 and store.version_ids() == ["1", "2"]

        # Roll forward to the untrained model 2, then fine-tune it on the body plus recent traffic.
        assert client.post(f"/models/{untrained}/activate", headers=ADMIN).headers["X-Model-Version"] == "2"
        url = start_job(client, use_recent_traffic=True, steps=60, learning_rate=1e-2)
        promoted, answers = follow_job(client, url)
        assert promoted["status"] == "succeeded", (promoted["error"], promoted["validation"])
        assert promoted["model_version"] == "3" and promoted["base_version"] == "2"
        # Early stopping may end it before the last step; every step run has its loss.
        assert promoted["progress"]["total"] == 60 and len(promoted["loss"]) == promoted["progress"]["step"] <= 60
        assert promoted["validation"]["candidate"] <= promoted["validation"]["active"]
        assert promoted["data"] == {"from_body": 6, "from_recent_traffic": 4, "train": 8, "held_out": 2}
        assert all(a.status_code == 200 for a in answers)
        assert {a.headers["X-Model-Version"] for a in answers} <= {"2", "3"}
        after = client.post("/allocate", json=dense, headers=API)
        assert after.headers["X-Model-Version"] == after.json()["model_version"] == "3"
        versions = {v["version"]: v for v in client.get("/models", headers=API).json()["versions"]}
        assert versions["3"]["lineage"] == ["3", "2"] and versions["3"]["active"]
        assert versions["3"]["metrics"]["held_out_mean_delay"] == promoted["validation"]["candidate"]

        # DELETE cancels a running job; nothing is published.
        url_long = start_job(client, steps=5000)
        assert client.delete(url_long, headers=ADMIN).status_code == 200
        cancelled, _ = follow_job(client, url_long)
        assert cancelled["status"] == "cancelled"
        assert client.delete(url_long, headers=ADMIN).status_code == 409
        assert client.get("/finetune/unknown", headers=ADMIN).status_code == 404
        assert store.version_ids() == ["1", "2", "3"]
    server.stop()

    # A restart keeps the active version and the job records.
    server = start_service(store.root, **SETTINGS)
    with server.client() as client:
        assert client.get("/readyz").json()["model_version"] == "3"
        assert client.get(url, headers=ADMIN).json()["status"] == "succeeded"
    server.stop()

    # Corrupt weights in the active version: refused, and the newest good version answers.
    weights = store.versions_dir / "3" / WEIGHTS_FILE
    weights.write_bytes(weights.read_bytes()[:-64])
    server = start_service(store.root, **SETTINGS)
    with server.client() as client:
        answer = client.post("/allocate", json=TRAFFIC, headers={**API, "X-Request-ID": "e2e-trace"})
        assert answer.status_code == 200 and answer.headers["X-Model-Version"] == "2"
        listing = client.get("/models", headers=API).json()
        assert listing["active"] == "3" and listing["serving"] == "2"
    server.stop()
    lines = [json.loads(line) for line in server.log().splitlines() if line.startswith("{")]
    assert any(line["level"] == "error" and "active model version 3 refused" in line["message"] for line in lines)
    assert any(
        line["request_id"] == "e2e-trace" and line.get("path") == "/allocate" and line["status"] == 200
        for line in lines
    )
