import json
import logging

import pytest
import torch

from model_store.store import (
    ACTIVE_FILE,
    MANIFEST_FILE,
    WEIGHTS_FILE,
    CorruptVersion,
    ModelStore,
    NoGoodVersion,
    UnknownVersion,
    sha256_of,
)
from service.core.data import paper_scenario
from service.core.model import LOGNN, LOGNNConfig


def tiny_model(seed: int) -> LOGNN:
    torch.manual_seed(seed)
    return LOGNN(LOGNNConfig(hidden=8, layers=1))


def outputs(model: LOGNN) -> torch.Tensor:
    scenario = paper_scenario(4, 2, torch.Generator().manual_seed(0))
    with torch.no_grad():
        scores = model(scenario.as_batch())
    return torch.cat(list(scores))


def publish(store: ModelStore, seed: int, parent: str | None = None, activate: bool = True) -> str:
    model = tiny_model(seed)
    return store.publish(
        model.config.to_dict(),
        model.state_dict(),
        parent=parent,
        training_data={"scenarios": seed},
        metrics={"mean_delay": float(seed)},
        activate=activate,
    )


def test_round_trip_rebuilds_identical_outputs(tmp_path):
    store = ModelStore(tmp_path, build=LOGNN.from_checkpoint)
    model = tiny_model(1)
    version = store.publish(
        model.config.to_dict(),
        model.state_dict(),
        parent=None,
        training_data={"scenarios": 8},
        metrics={"mean_delay": 1.5},
    )
    loaded = store.load(version)
    assert version == "1"
    assert loaded.model.config == model.config
    assert not loaded.model.training
    assert torch.equal(outputs(loaded.model), outputs(model.eval()))
    assert loaded.manifest["metrics"] == {"mean_delay": 1.5}
    assert loaded.manifest["training_data"] == {"scenarios": 8}
    assert loaded.manifest["parent"] is None
    assert len(loaded.manifest["sha256"]) == 64
    assert loaded.manifest["created_at"].endswith("+00:00")


def test_versions_count_up_and_record_lineage(tmp_path):
    store = ModelStore(tmp_path, build=LOGNN.from_checkpoint)
    first = publish(store, 1)
    second = publish(store, 2, parent=first)
    third = publish(store, 3, parent=second, activate=False)
    assert (first, second, third) == ("1", "2", "3")
    assert store.active_version() == "2"
    listed = {entry["version"]: entry for entry in store.versions()}
    assert listed["3"]["lineage"] == ["3", "2", "1"]
    assert listed["2"]["active"] and not listed["3"]["active"]
    assert all(entry["good"] for entry in listed.values())


def test_pointer_survives_reopen(tmp_path):
    store = ModelStore(tmp_path, build=LOGNN.from_checkpoint)
    publish(store, 1)
    publish(store, 2, parent="1")
    store.activate("1")
    reopened = ModelStore(tmp_path, build=LOGNN.from_checkpoint)
    assert reopened.active_version() == "1"
    assert reopened.active().version == "1"


def test_corrupt_weights_fall_back_to_newest_good_version(tmp_path, caplog):
    store = ModelStore(tmp_path, build=LOGNN.from_checkpoint)
    publish(store, 1)
    publish(store, 2, parent="1")
    publish(store, 3, parent="2")
    weights = tmp_path / "versions" / "3" / WEIGHTS_FILE
    weights.write_bytes(weights.read_bytes()[:-10] + b"0123456789")
    with pytest.raises(CorruptVersion, match="sha256"):
        store.load("3")
    with caplog.at_level(logging.ERROR):
        loaded = store.active()
    assert loaded.version == "2"
    assert "active model version 3 refused" in caplog.text
    assert {e["version"]: e["good"] for e in store.versions()} == {"1": True, "2": True, "3": False}


def test_partial_version_is_refused(tmp_path):
    store = ModelStore(tmp_path, build=LOGNN.from_checkpoint)
    publish(store, 1)
    partial = tmp_path / "versions" / "2"
    partial.mkdir()
    (partial / WEIGHTS_FILE).write_bytes((tmp_path / "versions" / "1" / WEIGHTS_FILE).read_bytes())
    with pytest.raises(CorruptVersion, match="partial"):
        store.load("2")
    with pytest.raises(CorruptVersion):
        store.activate("2")
    (tmp_path / ACTIVE_FILE).write_text("2\n")
    assert store.active().version == "1"
    # The next publish skips the partial directory's id instead of overwriting it.
    assert publish(store, 3) == "3"


def test_weights_that_do_not_fit_their_config_are_refused(tmp_path):
    store = ModelStore(tmp_path, build=LOGNN.from_checkpoint)
    publish(store, 1)
    weights = tmp_path / "versions" / "1" / WEIGHTS_FILE
    checkpoint = torch.load(weights, weights_only=True)
    checkpoint["config"]["hidden"] = 16
    torch.save(checkpoint, weights)
    manifest_path = tmp_path / "versions" / "1" / MANIFEST_FILE
    manifest = json.loads(manifest_path.read_text())
    manifest["sha256"] = sha256_of(weights)
    manifest_path.write_text(json.dumps(manifest))
    with pytest.raises(CorruptVersion, match="does not rebuild"):
        store.load("1")


def test_unknown_and_empty(tmp_path):
    store = ModelStore(tmp_path, build=LOGNN.from_checkpoint)
    assert store.active_version() is None
    assert store.versions() == []
    with pytest.raises(NoGoodVersion):
        store.active()
    with pytest.raises(UnknownVersion):
        store.load("7")
    with pytest.raises(UnknownVersion):
        store.activate("../etc")


def test_failed_publish_leaves_no_version(tmp_path):
    store = ModelStore(tmp_path, build=LOGNN.from_checkpoint)
    with pytest.raises(TypeError):
        store.publish(tiny_model(1).config.to_dict(), {}, parent=None, training_data={"bad": object()}, metrics={})
    assert store.version_ids() == []
    assert list((tmp_path / "versions").iterdir()) == []
    assert store.active_version() is None
