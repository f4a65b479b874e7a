"""POST /finetune refuses at once a job the publish gate could only reject."""

from tests.service.api.payloads import dense_body


def test_a_held_out_part_under_the_gates_minimum_is_a_422_naming_the_minimum(client):
    body = {"scenarios": [dense_body(4, 2, seed=k) for k in range(12)], "use_recent_traffic": False}
    response = client.post("/finetune", json=body)
    assert response.status_code == 422, response.text
    error = response.json()["error"]
    assert error["code"] == "invalid_input" and error["details"][0]["field"] == "scenarios"
    assert "needs at least 8 held-out scenarios" in error["message"]
    assert "would hold out 3 of 12" in error["message"] and "send at least 30 scenarios" in error["message"]
    service = client.app.state.service
    assert not service.jobs.busy() and not list(service.settings.model_store.glob("jobs/*.json"))
