"""The typed client against the real app (in-process TestClient): every route, every mapped error."""

from __future__ import annotations

import pytest

from clients import (
    AllocateRequest,
    Conflict,
    Forbidden,
    InvalidRequest,
    LognnClient,
    NotFound,
    PayloadTooLarge,
    Unauthorized,
)
from clients.mec_cell import MecCell, uniform_scenario


def sparse_twin(dense: AllocateRequest) -> AllocateRequest:
    links = [
        {"user": user.id, "server": server.id, "gain": gain}
        for user, row in zip(dense.users, dense.channel_gains)
        for server, gain in zip(dense.servers, row)
    ]
    return AllocateRequest(users=dense.users, servers=dense.servers, links=links)


def test_readiness_and_liveness(app_client):
    assert app_client.health().ok
    ready = app_client.ready()
    assert ready.ok and ready.status == "ready" and ready.model_version == "1"


def test_allocate_answer_honours_the_contract(app_client):
    request = uniform_scenario(9, 3, seed=1)
    answer = app_client.allocate(request)
    assert answer.solver == "lognn" and answer.model_version == "1" and answer.inference_ms > 0
    offload = {user.id: 0.0 for user in request.users}
    for link in answer.allocations:
        offload[link.user] += link.offload
    assert all(abs(total - 1) <= 1e-9 for total in offload.values())
    delays = [user.delay for user in answer.users]
    assert answer.predicted_delay.mean == pytest.approx(sum(delays) / len(delays), rel=1e-12)
    assert answer.predicted_delay.max == pytest.approx(max(delays), rel=1e-12)


def test_dense_and_sparse_requests_get_the_same_answer(app_client):
    dense = uniform_scenario(6, 2, seed=2)
    assert app_client.allocate(dense).predicted_delay.mean == pytest.approx(
        app_client.allocate(sparse_twin(dense)).predicted_delay.mean, rel=1e-9
    )


def test_solver_override_and_real_unit_cell(app_client):
    request = MecCell(12, 4, seed=3).request()
    answer = app_client.allocate(request, solver="equal-split")
    assert answer.solver == "equal-split" and answer.predicted_delay.mean > 0


def test_invalid_input_is_an_invalid_request_naming_the_field(app_client):
    body = uniform_scenario(2, 1).body()
    body["users"][1]["task_size"] = -1.0
    with pytest.raises(InvalidRequest) as caught:
        app_client.allocate(body)
    assert caught.value.status == 422 and "users[1].task_size" in str(caught.value.details)


def test_unknown_field_and_unknown_solver_are_rejected(app_client):
    with pytest.raises(InvalidRequest, match="not a known field"):
        app_client.allocate({**uniform_scenario(2, 1).body(), "priority": 3})
    with pytest.raises(InvalidRequest, match="unknown"):
        app_client.allocate(uniform_scenario(2, 1), solver="quantum-annealer")


def test_over_the_size_limit_is_payload_too_large(app_client):
    with pytest.raises(PayloadTooLarge) as caught:
        app_client.allocate(uniform_scenario(41, 2))
    assert caught.value.status == 413


def test_unknown_job_and_version_are_not_found(app_client):
    with pytest.raises(NotFound):
        app_client.get_job("no-such-job")
    with pytest.raises(NotFound):
        app_client.cancel_job("no-such-job")
    with pytest.raises(NotFound):
        app_client.activate("99")


def test_models_list_and_roll_forward_and_back(app_client):
    listing = app_client.models()
    assert [v.version for v in listing.versions] == ["1", "2"] and listing.active == "1"
    assert listing.versions[1].parent == "1" and listing.versions[1].lineage == ["2", "1"]
    try:
        assert app_client.activate("2").version == "2"
        assert app_client.active_model().version == "2"
        assert app_client.allocate(uniform_scenario(3, 1)).model_version == "2"
    finally:
        app_client.activate("1")
    assert app_client.active_model().version == "1"


@pytest.mark.live  # the fine-tune job's process
def test_second_finetune_conflicts_and_cancel_ends_the_first(app_client):
    app_client.allocate(uniform_scenario(6, 2))
    # Enough cells that the held-out share meets the gate's minimum; a smaller job is a 422.
    cells = [uniform_scenario(6, 2, seed=seed).body() for seed in range(32)]
    accepted = app_client.finetune({"scenarios": cells, "use_recent_traffic": True, "steps": 5000})
    try:
        with pytest.raises(Conflict):
            app_client.finetune({"steps": 1})
    finally:
        app_client.cancel_job(accepted.job_id)
    job = app_client.wait_for_job(accepted.job_id, poll_interval=0.1, timeout=30)
    assert job.status == "cancelled" and app_client.active_model().version == "1"


def test_metrics_are_prometheus_text(app_client):
    text = app_client.metrics()
    assert "# TYPE" in text and "lognn_" in text


def test_tokens_map_to_unauthorized_and_forbidden(guarded_app):
    request = uniform_scenario(3, 1)
    with pytest.raises(Unauthorized):
        LognnClient(http_client=guarded_app).allocate(request)
    with pytest.raises(Forbidden):
        LognnClient(http_client=guarded_app, token="wrong").allocate(request)
    api_only = LognnClient(http_client=guarded_app, token="api-secret")
    assert api_only.allocate(request).solver == "lognn"
    with pytest.raises(Forbidden):
        api_only.activate("1")
    both = LognnClient(http_client=guarded_app, token="api-secret", admin_token="admin-secret")
    assert both.activate("1").version == "1"
