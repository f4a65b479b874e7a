import threading
import time

import pytest
from prometheus_client.parser import text_string_to_metric_families

from tests.service.api.payloads import dense_body


def test_health_and_readiness(client):
    assert client.get("/healthz").json() == {"status": "ok"}
    assert client.head("/healthz").status_code == 200
    ready = client.get("/readyz")
    assert ready.status_code == 200 and ready.json()["model_version"] == "1"


def test_without_a_model_readiness_fails_and_allocate_falls_back(tmp_path, make_client):
    client = make_client(wait=False, model_store=tmp_path / "empty")
    deadline = time.monotonic() + 10
    service = client.app.state.service
    while "no usable model" not in service.not_ready_reason and time.monotonic() < deadline:
        time.sleep(0.02)
    ready = client.get("/readyz")
    assert ready.status_code == 503
    assert ready.headers["Retry-After"] == "1"
    assert "no usable model" in ready.json()["error"]["message"]
    answer = client.post("/allocate", json=dense_body(4, 2))
    assert answer.status_code == 200
    assert answer.json()["solver"] == "local-search"
    assert answer.json()["model_version"] is None
    assert answer.headers["X-Model-Version"] == "none"
    assert client.post("/finetune", json={}).status_code == 503


def scrape(client, **headers) -> dict:
    """Every sample of /metrics, parsed by prometheus_client's own parser: (name, labels) -> value."""
    samples = {}
    for family in text_string_to_metric_families(client.get("/metrics", headers=headers).text):
        for sample in family.samples:
            samples[(sample.name, tuple(sorted(sample.labels.items())))] = sample.value
    return samples


def test_metrics_cover_latency_inference_in_flight_jobs_and_version(client):
    client.post("/allocate", json=dense_body(4, 2))
    client.post("/allocate", json=dense_body(4, 2, solver="equal-split"))
    samples = scrape(client)
    lognn = [
        dict(labels)
        for name, labels in samples
        if name == "lognn_http_request_duration_seconds_count" and dict(labels).get("solver") == "lognn"
    ]
    assert len(lognn) == 1 and lognn[0]["route"] == "/allocate" and lognn[0]["status"] == "200"
    pipeline = lognn[0]["pipeline"]
    assert pipeline in ("network", "best-snr floor")
    equal_split = (
        ("method", "POST"),
        ("pipeline", ""),
        ("route", "/allocate"),
        ("solver", "equal-split"),
        ("status", "200"),
    )
    assert samples[("lognn_http_request_duration_seconds_count", equal_split)] == 1.0
    assert samples[("lognn_inference_seconds_count", (("pipeline", pipeline), ("solver", "lognn")))] == 1.0
    assert samples[("lognn_pipeline_wins_total", (("pipeline", pipeline),))] == 1.0
    assert samples[("lognn_http_requests_in_flight", ())] == 1.0  # the /metrics request itself
    info = [dict(labels) for name, labels in samples if name == "lognn_active_model_info"]
    assert info == [{"version": "1", "parent": "none", "created_at": info[0]["created_at"]}]
    assert info[0]["created_at"] not in ("None", "none")
    assert samples[("lognn_ready", ())] == 1.0
    assert samples[("lognn_finetune_running", ())] == 0.0


def test_metrics_have_no_created_series_and_include_process_and_platform(client):
    names = {name for name, _ in scrape(client)}
    assert not [name for name in names if name.endswith("_created")]
    assert {"process_resident_memory_bytes", "process_cpu_seconds_total", "python_info"} <= names
    assert all("None" not in value for _, labels in scrape(client) for _, value in labels)


def test_errors_are_counted_by_route_status_and_code(client):
    client.post("/allocate", json={"users": []})
    client.post("/allocate", json=dense_body(3, 2, model_version="99"))
    client.get("/nowhere")
    samples = scrape(client)
    errors = {labels: value for (name, labels), value in samples.items() if name == "lognn_http_errors_total"}
    assert errors[(("code", "invalid_input"), ("route", "/allocate"), ("status", "422"))] == 1.0
    assert errors[(("code", "model_version_not_found"), ("route", "/allocate"), ("status", "404"))] == 1.0
    assert errors[(("code", "not_found"), ("route", "unmatched"), ("status", "404"))] == 1.0


def test_the_schema_and_the_docs_assets_are_labelled_with_their_route(client):
    client.get("/openapi.json")
    client.get("/docs-assets/swagger-ui.css")
    routes = {
        dict(labels)["route"] for name, labels in scrape(client) if name.startswith("lognn_http_request_duration")
    }
    assert {"/openapi.json", "/docs-assets/{path}"} <= routes and "unmatched" not in routes


def test_readiness_saying_not_yet_is_no_error_but_other_503s_are(tmp_path, make_client):
    client = make_client(wait=False, model_store=tmp_path / "empty")
    assert client.get("/readyz").status_code == 503
    assert client.post("/finetune", json={}).status_code == 503
    samples = scrape(client)
    errors = {dict(labels)["route"] for name, labels in samples if name == "lognn_http_errors_total"}
    assert errors == {"/finetune"}
    readiness = (("method", "GET"), ("pipeline", ""), ("route", "/readyz"), ("solver", ""), ("status", "503"))
    assert samples[("lognn_http_request_duration_seconds_count", readiness)] >= 1.0


def test_every_503_without_a_model_says_when_to_retry(tmp_path, make_client):
    client = make_client(wait=False, model_store=tmp_path / "empty")
    answers = [client.get("/readyz"), client.get("/models/active"), client.post("/finetune", json={})]
    assert [answer.status_code for answer in answers] == [503, 503, 503]
    assert all(int(answer.headers["Retry-After"]) >= 1 for answer in answers)


def test_build_info_names_the_package_version_and_the_runtime(client):
    from importlib import metadata

    [build] = [dict(labels) for name, labels in scrape(client) if name == "lognn_build_info"]
    assert build["version"] == metadata.version("lognn-service")
    assert build["python"].count(".") == 2 and build["torch"].startswith("2.")


def test_a_batch_is_labelled_with_its_cells_solver_and_a_mixed_one_with_none(client):
    two = {"cells": [dense_body(3, 2), dense_body(4, 2)]}
    mixed = {"cells": [dense_body(3, 2), dense_body(4, 2, solver="equal-split")]}
    assert client.post("/allocate/batch", json=two).status_code == 200
    assert client.post("/allocate/batch", json=mixed).status_code == 200
    batches = [
        dict(labels)["solver"]
        for name, labels in scrape(client)
        if name == "lognn_http_request_duration_seconds_count" and dict(labels)["route"] == "/allocate/batch"
    ]
    assert sorted(batches) == ["", "lognn"]


@pytest.mark.live  # the quality sampler's solver process
def test_quality_gap_is_sampled_off_the_request_path(make_client):
    client = make_client(quality_sample=1.0)
    for seed in range(3):
        assert client.post("/allocate", json=dense_body(9, 3, seed=seed)).status_code == 200
        client.app.state.service.quality.drain()
    assert client.post("/allocate", json=dense_body(9, 3, solver="local-search")).status_code == 200
    samples = scrape(client)
    measured = samples[("lognn_quality_samples_total", (("outcome", "measured"), ("solver", "lognn")))]
    skipped = samples.get(("lognn_quality_samples_total", (("outcome", "skipped"), ("solver", "lognn"))), 0.0)
    assert measured + skipped == 3.0 and measured >= 1
    assert samples[("lognn_quality_gap_ratio_count", (("solver", "lognn"),))] == measured
    # lognn's answer keeps the best of its candidates, local-search runs longer: the gap is small.
    assert -0.5 < samples[("lognn_quality_gap_mean_ratio", (("solver", "lognn"),))] < 1.0
    assert not [
        labels
        for name, labels in samples
        if name == "lognn_quality_gap_mean_ratio" and ("solver", "local-search") in labels
    ]


def test_quality_sampling_is_off_by_default(client):
    client.post("/allocate", json=dense_body(4, 2))
    assert not [name for name, _ in scrape(client) if name.startswith("lognn_quality_samples")]


def test_openapi_documents_the_request_bodies(client):
    assert client.get("/docs").status_code == 200
    schema = client.get("/openapi.json").json()
    body = schema["paths"]["/allocate"]["post"]["requestBody"]["content"]["application/json"]["schema"]
    assert body == {"$ref": "#/components/schemas/AllocateRequest"}
    assert "channel_gains" in schema["components"]["schemas"]["DenseCell"]["properties"]
    assert "UserIn" in schema["components"]["schemas"]


def test_concurrency_limit_without_a_queue_answers_429_with_retry_after(make_client):
    client = make_client(max_concurrent_requests=1, queue_length=0)
    service = client.app.state.service
    release, entered = threading.Event(), threading.Event()
    solve = service.solving.solve_lognn_together

    def slow_solve(requests):
        entered.set()
        release.wait(10)
        return solve(requests)

    service.solving.solve_lognn_together = slow_solve
    first: dict = {}
    worker = threading.Thread(target=lambda: first.update(response=client.post("/allocate", json=dense_body(4, 2))))
    worker.start()
    assert entered.wait(10)
    rejected = client.post("/allocate", json=dense_body(4, 2))
    release.set()
    worker.join(10)
    assert rejected.status_code == 429
    assert int(rejected.headers["Retry-After"]) >= 1
    assert rejected.json()["error"]["code"] == "overloaded"
    assert first["response"].status_code == 200
    assert client.post("/allocate", json=dense_body(4, 2)).status_code == 200


def test_an_unexpected_error_is_a_500_in_the_error_body_with_the_headers(client):
    def broken(requests):
        raise RuntimeError("solver exploded")

    client.app.state.service.solving.solve_lognn_together = broken
    response = client.post("/allocate", json=dense_body(4, 2), headers={"X-Request-ID": "boom-1"})
    assert response.status_code == 500
    assert response.json()["error"]["code"] == "internal_error"
    assert response.headers["X-Model-Version"] == "1"
    assert response.headers["X-Request-ID"] == "boom-1"
    assert client.get("/healthz").status_code == 200
