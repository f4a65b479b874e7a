import threading
import time

from prometheus_client.parser import text_string_to_metric_families

from tests.service.api.payloads import dense_body


def test_health_and_readiness(client):
    assert client.get("/healthz").json() == {"status": "ok", "model_version": None, "detail": None}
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


def test_metrics_cover_latency_inference_in_flight_jobs_and_version(client):
    client.post("/allocate", json=dense_body(4, 2))
    client.post("/allocate", json=dense_body(4, 2, solver="equal-split"))
    samples = {}
    for family in text_string_to_metric_families(client.get("/metrics").text):
        for sample in family.samples:
            samples[(sample.name, tuple(sorted(sample.labels.items())))] = sample.value
    allocate = (("method", "POST"), ("route", "/allocate"), ("solver", "lognn"), ("status", "200"))
    assert samples[("lognn_http_request_duration_seconds_count", allocate)] == 1.0
    equal_split = (("method", "POST"), ("route", "/allocate"), ("solver", "equal-split"), ("status", "200"))
    assert samples[("lognn_http_request_duration_seconds_count", equal_split)] == 1.0
    assert samples[("lognn_inference_seconds_count", (("solver", "lognn"),))] == 1.0
    assert samples[("lognn_http_requests_in_flight", ())] == 1.0  # the /metrics request itself
    info = [labels for name, labels in samples if name == "lognn_active_model_info"]
    assert len(info) == 1 and dict(info[0])["version"] == "1"
    assert samples[("lognn_ready", ())] == 1.0


def test_openapi_documents_the_request_bodies(client):
    assert client.get("/docs").status_code == 200
    schema = client.get("/openapi.json").json()
    body = schema["paths"]["/allocate"]["post"]["requestBody"]["content"]["application/json"]["schema"]
    assert body == {"$ref": "#/components/schemas/AllocateRequest"}
    assert "channel_gains" in schema["components"]["schemas"]["AllocateRequest"]["properties"]
    assert "UserIn" in schema["components"]["schemas"]


def test_concurrency_limit_answers_429_with_retry_after(make_client):
    client = make_client(max_concurrent_requests=1, retry_after_s=3)
    service = client.app.state.service
    release, entered = threading.Event(), threading.Event()
    solve = service.solve

    def slow_solve(scenario, solver, options):
        entered.set()
        release.wait(10)
        return solve(scenario, solver, options)

    service.solve = slow_solve
    first: dict = {}
    worker = threading.Thread(target=lambda: first.update(response=client.post("/allocate", json=dense_body(4, 2))))
    worker.start()
    assert entered.wait(10)
    rejected = client.post("/allocate", json=dense_body(4, 2))
    release.set()
    worker.join(10)
    assert rejected.status_code == 429
    assert rejected.headers["Retry-After"] == "3"
    assert rejected.json()["error"]["code"] == "overloaded"
    assert first["response"].status_code == 200
    assert client.post("/allocate", json=dense_body(4, 2)).status_code == 200


def test_an_unexpected_error_is_a_500_in_the_error_body_with_the_headers(client):
    def broken(scenario, solver, options):
        raise RuntimeError("solver exploded")

    client.app.state.service.solve = broken
    response = client.post("/allocate", json=dense_body(4, 2), headers={"X-Request-ID": "boom-1"})
    assert response.status_code == 500
    assert response.json()["error"]["code"] == "internal_error"
    assert response.headers["X-Model-Version"] == "1"
    assert response.headers["X-Request-ID"] == "boom-1"
    assert client.get("/healthz").status_code == 200
