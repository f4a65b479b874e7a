import torch

from model_store.store import WEIGHTS_FILE
from tests.conftest import publish_fresh
from tests.service.api.payloads import dense_body


def publish_second(store, activate: bool = False) -> str:
    torch.manual_seed(7)
    return publish_fresh(
        store, parent="1", training_data={"source": "test"}, metrics={"held_out_mean_delay": 1.0}, activate=activate
    )


def test_models_lists_versions_with_metrics_and_lineage(model_store_copy, make_client):
    second = publish_second(model_store_copy)
    client = make_client()
    listing = client.get("/models").json()
    assert listing["active"] == listing["serving"] == "1"
    entries = {entry["version"]: entry for entry in listing["versions"]}
    assert entries[second]["lineage"] == [second, "1"]
    assert entries[second]["metrics"] == {"held_out_mean_delay": 1.0}
    assert entries[second]["good"] and not entries[second]["serving"]
    assert len(entries[second]["sha256"]) == 64


def test_activation_rolls_forward_and_back(model_store_copy, make_client):
    second = publish_second(model_store_copy)
    client = make_client()
    forward = client.post(f"/models/{second}/activate")
    assert forward.status_code == 200 and forward.json()["serving"]
    assert forward.headers["X-Model-Version"] == second
    answer = client.post("/allocate", json=dense_body(4, 2))
    assert answer.headers["X-Model-Version"] == answer.json()["model_version"] == second
    assert client.get("/models/active").json()["version"] == second
    assert model_store_copy.active_version() == second
    back = client.post("/models/1/activate")
    assert back.status_code == 200
    assert client.post("/allocate", json=dense_body(4, 2)).headers["X-Model-Version"] == "1"


def test_unknown_version_is_404_and_corrupt_version_is_409(model_store_copy, make_client):
    second = publish_second(model_store_copy)
    (model_store_copy.versions_dir / second / WEIGHTS_FILE).write_bytes(b"not a checkpoint")
    client = make_client()
    unknown = client.post("/models/99/activate")
    assert unknown.status_code == 404 and unknown.json()["error"]["code"] == "not_found"
    corrupt = client.post(f"/models/{second}/activate")
    assert corrupt.status_code == 409 and corrupt.json()["error"]["code"] == "version_corrupt"
    assert "sha256" in corrupt.json()["error"]["message"]
    assert client.get("/models/active").json()["version"] == "1"
    entries = {entry["version"]: entry for entry in client.get("/models").json()["versions"]}
    assert not entries[second]["good"]


def test_corrupt_active_version_falls_back_to_the_previous_good_one(model_store_copy, make_client, caplog):
    second = publish_second(model_store_copy, activate=True)
    weights = model_store_copy.versions_dir / second / WEIGHTS_FILE
    weights.write_bytes(weights.read_bytes()[:100])
    client = make_client()
    assert client.get("/readyz").json()["model_version"] == "1"
    assert client.post("/allocate", json=dense_body(4, 2)).headers["X-Model-Version"] == "1"
    assert f"active model version {second} refused" in caplog.text


def test_finetune_validation_names_the_scenario_and_field(client):
    good = dense_body(4, 2)
    bad = dense_body(4, 2)
    bad["channel_gains"][1] = [0.5]
    response = client.post("/finetune", json={"scenarios": [good, bad]})
    assert response.status_code == 422
    assert response.json()["error"]["details"][0] == {
        "field": "scenarios[1].channel_gains[1]",
        "message": "scenarios[1].channel_gains row 1 has 1 value, expected 2 (one per server)",
    }
    too_many = client.post("/finetune", json={"scenarios": [good, good], "steps": 10**6})
    assert too_many.status_code == 422 and too_many.json()["error"]["details"][0]["field"] == "steps"
    alone = client.post("/finetune", json={"scenarios": [good], "use_recent_traffic": False})
    assert alone.status_code == 422
    assert "at least 2 scenarios, got 1" in alone.json()["error"]["message"]
    unknown = client.post("/finetune", json={"epochs": 3})
    assert unknown.status_code == 422 and unknown.json()["error"]["details"][0]["field"] == "epochs"
    assert client.app.state.service.jobs.busy() is False


def test_active_model_survives_its_directory_being_removed(model_store_copy, client):
    import shutil

    shutil.rmtree(model_store_copy.versions_dir / "1")
    active = client.get("/models/active")
    assert active.status_code == 200
    assert active.json()["serving"] and not active.json()["good"]
    assert client.post("/allocate", json=dense_body(4, 2)).headers["X-Model-Version"] == "1"
