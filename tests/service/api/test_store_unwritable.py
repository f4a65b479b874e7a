"""A model store that cannot be written (read-only or full): a 503 with the reason, nothing changed."""

from __future__ import annotations

import errno

from tests.service.api.conftest import wait_ready


def _read_only(*args, **kwargs):
    raise OSError(errno.EROFS, "Read-only file system")


def test_finetune_and_activate_on_a_read_only_store_are_503s(make_client, monkeypatch):
    with make_client() as client:
        wait_ready(client)
        monkeypatch.setattr("service.jobs.runner.atomic_write", _read_only)
        monkeypatch.setattr("model_store.store.atomic_write", _read_only)
        scenarios = [
            {
                "users": [{"id": f"u{k}", "task_size": 0.5}],
                "servers": [{"id": "s", "cpu": 1.0}],
                "channel_gains": [[0.5]],
            }
            for k in range(32)  # enough for the gate's held-out minimum, so the store is reached
        ]
        response = client.post("/finetune", json={"scenarios": scenarios, "steps": 5})
        assert response.status_code == 503, response.text
        assert response.json()["error"]["code"] == "store_unwritable"
        assert "Read-only file system" in response.json()["error"]["message"]
        activated = client.post("/models/1/activate")
        assert activated.status_code == 503, activated.text
        assert activated.json()["error"]["code"] == "store_unwritable"
        assert client.get("/models/active").json()["version"] == "1"
