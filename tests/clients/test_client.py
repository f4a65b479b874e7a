"""The typed client over httpx.MockTransport: bodies, tokens, every error status, retries,
timeouts, and requests refused before they are sent."""

from __future__ import annotations

import asyncio
import json
import socket
import ssl

import httpx
import pydantic
import pytest

from clients import (
    AllocateRequest,
    AllocateResponse,
    ApiError,
    AsyncLognnClient,
    BatchRequest,
    Conflict,
    ErrorItem,
    FinetuneRequest,
    Forbidden,
    InvalidRequest,
    LognnClient,
    LognnError,
    NotFound,
    NoWriter,
    Overloaded,
    PayloadTooLarge,
    ResponseFormatError,
    ServerError,
    StoreUnwritable,
    Timeout,
    TransportError,
    Unauthorized,
    Unavailable,
    User,
    WaitTimeout,
    WarmStart,
)
from clients.client import retry_after_seconds

REQUEST = AllocateRequest(
    users=[{"id": "u1", "task_size": 0.42}], servers=[{"id": "s1", "cpu": 0.8}], channel_gains=[[0.31]]
)
ANSWER = {
    "model_version": "3",
    "solver": "lognn",
    "allocations": [{"user": "u1", "server": "s1", "offload": 1.0, "power": 1.0, "cpu": 0.8}],
    "users": [{"id": "u1", "delay": 0.53, "transmission_delay": 0.01, "computing_delay": 0.52}],
    "predicted_delay": {"mean": 0.53, "total": 0.53, "max": 0.53},
    "inference_ms": 1.7,
}


def job_body(status: str, step: int = 0) -> dict:
    return {
        "job_id": "j1",
        "status": status,
        "progress": {"step": step, "total": 4},
        "loss": [1.0] * step,
        "validation": {"active": 2.0, "candidate": 1.5},
        "model_version": "4" if status == "succeeded" else None,
        "base_version": "3",
        "data": {},
        "created_at": "2026-12-13T01:00:00Z",
    }


def error_body(code: str, message: str, details: list | None = None) -> dict:
    return {"error": {"code": code, "message": message, "details": details or []}}


def client_for(handler, **options) -> LognnClient:
    """A client over ``handler`` whose waits are recorded in ``client.sleeps``, not slept; the
    jitter draws 1.0 unless ``rng`` says otherwise, so each wait is its upper bound."""
    http = httpx.Client(transport=httpx.MockTransport(handler), base_url="http://service")
    sleeps: list[float] = []
    client = LognnClient(http_client=http, sleep=sleeps.append, **{"rng": lambda: 1.0, **options})
    client.sleeps = sleeps
    return client


def test_allocate_sends_the_spec_body_and_parses_the_answer():
    seen = []

    def handler(request: httpx.Request) -> httpx.Response:
        seen.append(request)
        return httpx.Response(200, json=ANSWER, headers={"X-Model-Version": "3"})

    answer = client_for(handler).allocate(REQUEST, solver="local-search")
    body = json.loads(seen[0].content)
    # Unset optional fields stay out, so the service applies its own defaults.
    assert body == {
        "users": [{"id": "u1", "task_size": 0.42}],
        "servers": [{"id": "s1", "cpu": 0.8}],
        "channel_gains": [[0.31]],
        "solver": "local-search",
    }
    assert seen[0].method == "POST" and seen[0].url == "http://service/allocate"
    assert answer.predicted_delay.mean == 0.53 and answer.allocations[0].server == "s1"
    assert answer.model_version == "3"


def test_allocate_options_override_the_request_and_warm_start_keeps_local_users():
    seen = []

    def handler(request: httpx.Request) -> httpx.Response:
        seen.append(json.loads(request.content))
        return httpx.Response(200, json=ANSWER)

    client = client_for(handler)
    answer = client.allocate(REQUEST, model_version="2", time_budget_ms=20, warm_start={"u1": None, "u2": "s1"})
    assert seen[0]["model_version"] == "2" and seen[0]["time_budget_ms"] == 20
    assert seen[0]["warm_start"] == [{"user": "u1", "server": None}, {"user": "u2", "server": "s1"}]
    client.allocate(REQUEST, warm_start=answer.association())
    assert seen[1]["warm_start"] == [{"user": "u1", "server": "s1"}]
    client.allocate({**REQUEST.body(), "solver": "ga"})
    assert seen[2]["solver"] == "ga" and "warm_start" not in seen[2]


def test_association_is_each_users_largest_share():
    answer = AllocateResponse.model_validate(
        {
            **ANSWER,
            "allocations": [
                {"user": "u1", "server": "s1", "offload": 0.3, "power": 1.0, "cpu": 0.1},
                {"user": "u1", "server": None, "offload": 0.7, "power": 0.0, "cpu": 0.2},
                {"user": "u2", "server": "s2", "offload": 1.0, "power": 0.5, "cpu": 0.4},
            ],
        }
    )
    assert answer.association() == {"u1": None, "u2": "s2"}


def test_allocate_batch_sends_every_cell_and_reads_answers_and_errors():
    seen = []

    def handler(request: httpx.Request) -> httpx.Response:
        seen.append(request)
        refused = error_body("invalid_input", "bad cell", [{"field": "cells[1].users", "message": "bad cell"}])
        return httpx.Response(200, json={"results": [ANSWER, refused]})

    result = client_for(handler).allocate_batch([REQUEST, REQUEST.body()], solver="lognn", time_budget_ms=5)
    assert seen[0].url == "http://service/allocate/batch"
    cells = json.loads(seen[0].content)["cells"]
    assert len(cells) == 2 and all(cell["solver"] == "lognn" and cell["time_budget_ms"] == 5 for cell in cells)
    first, second = result.results
    assert isinstance(first, AllocateResponse) and first.predicted_delay.mean == 0.53
    assert isinstance(second, ErrorItem) and second.code == "invalid_input" and second.message == "bad cell"
    assert result.answers == [first, None]


def test_async_allocate_batch_and_options():
    seen = []

    def handler(request: httpx.Request) -> httpx.Response:
        seen.append(json.loads(request.content))
        return httpx.Response(200, json={"results": [ANSWER]} if request.url.path.endswith("batch") else ANSWER)

    async def scenario():
        http = httpx.AsyncClient(transport=httpx.MockTransport(handler), base_url="http://s")
        client = AsyncLognnClient(http_client=http)
        batch = await client.allocate_batch(BatchRequest(cells=[REQUEST]), model_version="1")
        single = await client.allocate(REQUEST, warm_start=[WarmStart(user="u1", server=None)], time_budget_ms=3)
        await http.aclose()
        return batch, single

    batch, single = asyncio.run(scenario())
    assert batch.results[0].model_version == "3" and single.solver == "lognn"
    assert seen[0] == {"cells": [{**REQUEST.body(), "model_version": "1"}]}
    assert seen[1]["warm_start"] == [{"user": "u1", "server": None}] and seen[1]["time_budget_ms"] == 3


def test_tokens_api_on_allocate_admin_on_finetune():
    seen = {}

    def handler(request: httpx.Request) -> httpx.Response:
        seen[request.url.path] = request.headers.get("Authorization")
        if request.url.path == "/finetune":
            return httpx.Response(202, json={"job_id": "j1", "status_url": "/finetune/j1"})
        return httpx.Response(200, json=ANSWER)

    client = client_for(handler, token="api", admin_token="admin")
    client.allocate(REQUEST)
    accepted = client.finetune(FinetuneRequest(steps=5))
    assert seen == {"/allocate": "Bearer api", "/finetune": "Bearer admin"}
    assert accepted.job_id == "j1"


def test_no_token_sends_no_authorization_header():
    seen = []
    client = client_for(lambda request: seen.append(request) or httpx.Response(200, json=ANSWER))
    client.allocate(REQUEST)
    assert "Authorization" not in seen[0].headers


@pytest.mark.parametrize(
    "status, error_type",
    [
        (401, Unauthorized),
        (403, Forbidden),
        (404, NotFound),
        (409, Conflict),
        (413, PayloadTooLarge),
        (422, InvalidRequest),
        (429, Overloaded),
        (503, Overloaded),
        (500, ServerError),
        (502, ServerError),
        (400, ApiError),
    ],
)
def test_every_error_status_maps_to_its_exception(status, error_type):
    details = [{"field": "users[0].task_size", "message": "users[0].task_size must be > 0"}]

    def handler(request: httpx.Request) -> httpx.Response:
        return httpx.Response(status, json=error_body("some_code", "went wrong", details))

    with pytest.raises(error_type) as caught:
        client_for(handler, retries=0).allocate(REQUEST)
    error = caught.value
    assert type(error) is error_type and isinstance(error, ApiError) and isinstance(error, LognnError)
    assert (error.status, error.code, error.message, error.details) == (status, "some_code", "went wrong", details)


def test_error_without_spec_body_still_maps():
    client = client_for(lambda request: httpx.Response(502, text="Bad Gateway from proxy"), retries=0)
    with pytest.raises(ServerError) as caught:
        client.health()
    assert caught.value.status == 502 and "Bad Gateway" in caught.value.message


@pytest.mark.parametrize(
    "code, error_type", [("not_ready", Overloaded), ("store_unwritable", StoreUnwritable), ("no_writer", NoWriter)]
)
def test_a_503_is_told_apart_by_its_code(code, error_type):
    client = client_for(lambda request: httpx.Response(503, json=error_body(code, "not now")), retries=0)
    with pytest.raises(error_type) as caught:
        client.finetune()
    assert type(caught.value) is error_type and isinstance(caught.value, Unavailable)
    assert not isinstance(caught.value, Overloaded) or code == "not_ready"


def test_overload_is_retried_after_retry_after_plus_jitter():
    answers = iter(
        [
            httpx.Response(429, json=error_body("overloaded", "busy"), headers={"Retry-After": "2"}),
            httpx.Response(503, json=error_body("no_writer", "no trainer"), headers={"Retry-After": "1"}),
            httpx.Response(200, json=ANSWER),
        ]
    )
    draws = iter([0.5, 0.25])
    client = client_for(lambda request: next(answers), retries=3, backoff=0.4, rng=lambda: next(draws))
    assert client.allocate(REQUEST).solver == "lognn"
    # Never before Retry-After; the jitter spreads the clients it sent away over `backoff` seconds.
    assert client.sleeps == [2.0 + 0.5 * 0.4, 1.0 + 0.25 * 0.4]


def test_without_retry_after_the_backoff_doubles_up_to_the_cap_with_full_jitter():
    draws = iter([0.5, 0.5, 0.5, 0.25])
    client = client_for(
        lambda request: httpx.Response(429, json=error_body("overloaded", "busy")),
        retries=4,
        backoff=0.5,
        max_backoff=1.5,
        rng=lambda: next(draws),
    )
    with pytest.raises(Overloaded) as caught:
        client.allocate(REQUEST)
    assert client.sleeps == [0.25, 0.5, 0.75, 0.375]
    assert caught.value.retry_after is None


def test_the_default_jitter_draws_a_different_wait_for_each_client():
    def busy(request: httpx.Request) -> httpx.Response:
        return httpx.Response(429, json=error_body("overloaded", "busy"))

    waits = []
    for _ in range(5):
        sleeps: list[float] = []
        http = httpx.Client(transport=httpx.MockTransport(busy), base_url="http://service")
        with pytest.raises(Overloaded):
            LognnClient(http_client=http, retries=1, backoff=1.0, sleep=sleeps.append).allocate(REQUEST)
        waits += sleeps
    assert len(set(waits)) == 5 and all(0 <= wait < 1.0 for wait in waits)


def test_retries_are_bounded_and_the_last_error_carries_retry_after():
    calls = []

    def handler(request: httpx.Request) -> httpx.Response:
        calls.append(request)
        return httpx.Response(429, json=error_body("overloaded", "busy"), headers={"Retry-After": "3"})

    client = client_for(handler, retries=2, max_backoff=10, rng=lambda: 0.0)
    with pytest.raises(Overloaded) as caught:
        client.allocate(REQUEST)
    assert len(calls) == 3 and client.sleeps == [3.0, 3.0]
    assert caught.value.retry_after == 3.0


def test_a_retry_after_beyond_max_backoff_is_raised_not_waited_early():
    calls = []

    def handler(request: httpx.Request) -> httpx.Response:
        calls.append(request)
        return httpx.Response(429, json=error_body("overloaded", "busy"), headers={"Retry-After": "120"})

    client = client_for(handler, max_backoff=4.0)
    with pytest.raises(Overloaded) as caught:
        client.allocate(REQUEST)
    assert len(calls) == 1 and client.sleeps == [] and caught.value.retry_after == 120.0


@pytest.mark.parametrize("status", [409, 422, 500])
def test_other_errors_are_not_retried(status):
    calls = []
    client = client_for(lambda request: calls.append(1) or httpx.Response(status, json=error_body("x", "y")))
    with pytest.raises(ApiError):
        client.allocate(REQUEST)
    assert len(calls) == 1 and client.sleeps == []


def test_retry_after_parses_seconds_and_http_dates():
    assert retry_after_seconds("5") == 5.0
    assert retry_after_seconds(None) is None and retry_after_seconds("soon") is None
    assert retry_after_seconds("Wed, 21 Oct 2015 07:28:00 GMT") == 0.0


def refusing_then_answering(refusals: int, answer: dict | None = None):
    """A handler that refuses the connection ``refusals`` times, then answers ``answer``."""
    calls = []

    def handler(request: httpx.Request) -> httpx.Response:
        calls.append(request.url.path)
        if len(calls) <= refusals:
            raise httpx.ConnectError("[Errno 111] Connection refused", request=request)
        return httpx.Response(200, json=ANSWER if answer is None else answer)

    return handler, calls


def test_a_refused_connection_is_retried_with_backoff():
    handler, calls = refusing_then_answering(2)
    client = client_for(handler, retries=3, backoff=0.5)
    assert client.allocate(REQUEST).solver == "lognn"
    assert len(calls) == 3 and client.sleeps == [0.5, 1.0]


def test_a_refused_connection_is_retried_even_for_a_fine_tune():
    handler, calls = refusing_then_answering(1, {"job_id": "j1", "status_url": "/finetune/j1"})
    assert client_for(handler, retries=1).finetune().job_id == "j1"
    assert len(calls) == 2


def test_refusals_past_the_retries_are_a_transport_error_saying_it_was_not_sent():
    handler, calls = refusing_then_answering(10)
    with pytest.raises(TransportError) as caught:
        client_for(handler, retries=2).allocate(REQUEST)
    assert len(calls) == 3 and caught.value.sent is False and not isinstance(caught.value, Timeout)
    assert isinstance(caught.value.__cause__, httpx.ConnectError)


def test_a_real_refused_port_is_retried_then_raised():
    with socket.socket() as probe:  # a loopback port that nothing listens on once closed
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    sleeps: list[float] = []
    client = LognnClient(base_url=f"http://127.0.0.1:{port}", retries=2, sleep=sleeps.append, rng=lambda: 1.0)
    with pytest.raises(TransportError, match="ConnectError"):
        client.models()
    assert sleeps == [0.5, 1.0]
    client.close()


def connection_broken_after_sending(request: httpx.Request) -> httpx.Response:
    raise httpx.RemoteProtocolError("Server disconnected without sending a response.", request=request)


def test_a_connection_broken_after_sending_is_retried_only_when_repeating_is_harmless():
    client = client_for(connection_broken_after_sending, retries=2)
    with pytest.raises(TransportError) as caught:
        client.allocate(REQUEST)
    assert len(client.sleeps) == 2 and caught.value.sent is True
    client = client_for(connection_broken_after_sending, retries=2)
    with pytest.raises(TransportError):
        client.finetune()  # a second POST /finetune could start a second job
    assert client.sleeps == []


def test_health_probes_are_never_retried():
    handler, calls = refusing_then_answering(10)
    with pytest.raises(TransportError):
        client_for(handler).health()
    assert len(calls) == 1


@pytest.mark.parametrize(
    "failure", [httpx.ReadTimeout("timed out"), httpx.ConnectTimeout("timed out"), httpx.WriteTimeout("timed out")]
)
def test_a_timeout_is_a_timeout_error(failure):
    def handler(request: httpx.Request) -> httpx.Response:
        failure.request = request
        raise failure

    client = client_for(handler, retries=1)
    with pytest.raises(Timeout) as caught:
        client.allocate(REQUEST)
    assert isinstance(caught.value, TransportError) and isinstance(caught.value, LognnError)
    # A connect timeout sent nothing, so it is retried like a refusal; a read timeout is not.
    assert caught.value.sent is not isinstance(failure, httpx.ConnectTimeout)
    assert len(client.sleeps) == (1 if isinstance(failure, httpx.ConnectTimeout) else 0)


@pytest.mark.parametrize("timeout", [2.5, httpx.Timeout(5.0, connect=1.0)])
def test_timeout_takes_seconds_or_an_httpx_timeout_and_reaches_each_request(timeout):
    seen = []

    def handler(request: httpx.Request) -> httpx.Response:
        seen.append(request.extensions["timeout"])
        return httpx.Response(200, json=ANSWER)

    client_for(handler, timeout=timeout).allocate(REQUEST)
    assert seen == [httpx.Timeout(timeout).as_dict()]


def test_an_injected_client_keeps_its_timeouts_unless_one_is_given():
    seen = []

    def handler(request: httpx.Request) -> httpx.Response:
        seen.append(request.extensions["timeout"])
        return httpx.Response(200, json=ANSWER)

    http = httpx.Client(transport=httpx.MockTransport(handler), base_url="http://service", timeout=7.0)
    LognnClient(http_client=http).allocate(REQUEST)
    assert seen == [httpx.Timeout(7.0).as_dict()]


def test_an_own_https_client_verifies_certificates_against_a_ca_bundle():
    with LognnClient(base_url="https://edge.example:8443") as client:
        context = client._http._transport._pool._ssl_context
        assert context.verify_mode == ssl.CERT_REQUIRED and context.check_hostname
        assert context.cert_store_stats()["x509_ca"] > 0


def test_a_typo_in_a_request_model_is_an_invalid_request_naming_the_field():
    with pytest.raises(InvalidRequest) as caught:
        AllocateRequest(users=[{"id": "u1", "task_sise": 0.4}], servers=[{"id": "s1", "cpu": 1.0}], links=[])
    error = caught.value
    assert isinstance(error, LognnError) and not isinstance(error, pydantic.ValidationError)
    assert error.sent is False and (error.status, error.code) == (422, "invalid_input")
    assert {detail["field"] for detail in error.details} == {"users[0].task_size", "users[0].task_sise"}
    assert "not sent" in str(error) and "users[0].task_sise is not a known field" in str(error.details)
    with pytest.raises(InvalidRequest, match=r"cells\[1\]\.users\[0\]\.task_size must be a valid number"):
        BatchRequest.model_validate(
            {"cells": [REQUEST.body(), {**REQUEST.body(), "users": [{"id": "u", "task_size": "x"}]}]}
        )
    with pytest.raises(InvalidRequest, match="task_size is required"):
        User(id="u1")
    with pytest.raises(InvalidRequest, match="is not a known field"):
        AllocateRequest.model_validate_json(json.dumps({**REQUEST.body(), "solvr": "ga"}))


def test_a_cell_with_neither_gains_nor_links_is_refused_before_sending():
    calls = []
    client = client_for(lambda request: calls.append(request) or httpx.Response(200, json=ANSWER))
    bare = {"users": [{"id": "u1", "task_size": 0.4}], "servers": [{"id": "s1", "cpu": 1.0}]}
    with pytest.raises(InvalidRequest, match="one of channel_gains"):
        AllocateRequest(**bare)
    with pytest.raises(InvalidRequest, match="not both"):
        AllocateRequest(**bare, channel_gains=[[0.3]], links=[{"user": "u1", "server": "s1", "gain": 0.3}])
    with pytest.raises(InvalidRequest, match="one of channel_gains") as caught:
        client.allocate(bare)
    assert caught.value.sent is False
    with pytest.raises(InvalidRequest, match=r"cells\[1\] one of channel_gains"):
        client.allocate_batch([REQUEST, bare])
    assert calls == []


def test_malformed_success_body_is_a_response_format_error():
    client = client_for(lambda request: httpx.Response(200, json={"solver": "lognn"}))
    with pytest.raises(ResponseFormatError):
        client.allocate(REQUEST)
    with pytest.raises(ResponseFormatError):
        client_for(lambda request: httpx.Response(200, text="<html>")).get_job("j1")


def test_readiness_503_is_an_answer_not_an_error():
    def handler(request: httpx.Request) -> httpx.Response:
        if request.url.path == "/readyz":
            return httpx.Response(
                503, json=error_body("not_ready", "the model is warming up"), headers={"Retry-After": "1"}
            )
        return httpx.Response(200, json={"status": "ok"})

    client = client_for(handler)
    live, ready = client.health(), client.ready()
    assert live.ok and live.status == "ok"
    assert not ready.ok and ready.status_code == 503
    assert (ready.status, ready.detail) == ("not_ready", "the model is warming up")
    assert client.sleeps == []


def test_models_activate_cancel_and_metrics_routes():
    seen = []
    version = {
        "version": "2",
        "active": True,
        "serving": True,
        "good": True,
        "parent": "1",
        "lineage": ["1", "2"],
        "metrics": {"mean_delay": 1.2},
    }

    def handler(request: httpx.Request) -> httpx.Response:
        seen.append((request.method, request.url.path))
        if request.url.path == "/models":
            return httpx.Response(200, json={"active": "2", "serving": "2", "versions": [version]})
        if request.url.path == "/metrics":
            return httpx.Response(200, text="lognn_requests_total 3\n")
        if request.url.path.startswith("/finetune"):
            return httpx.Response(200, json=job_body("cancelled"))
        return httpx.Response(200, json=version)

    client = client_for(handler)
    listing = client.models()
    assert listing.active == "2" and listing.versions[0].lineage == ["1", "2"]
    assert client.active_model().version == "2"
    assert client.activate("2").parent == "1"
    assert client.cancel_job("j1").status == "cancelled"
    assert client.metrics().startswith("lognn_requests_total")
    assert seen == [
        ("GET", "/models"),
        ("GET", "/models/active"),
        ("POST", "/models/2/activate"),
        ("DELETE", "/finetune/j1"),
        ("GET", "/metrics"),
    ]


def test_wait_for_job_reports_progress_until_finished():
    states = iter([job_body("queued"), job_body("running", 2), job_body("succeeded", 4)])
    client = client_for(lambda request: httpx.Response(200, json=next(states)))
    seen = []
    job = client.wait_for_job("j1", poll_interval=0.25, timeout=60, progress=seen.append)
    assert [j.status for j in seen] == ["queued", "running", "succeeded"]
    assert job.finished and job.model_version == "4" and job.validation.candidate == 1.5
    assert client.sleeps == [0.25, 0.25]


def test_wait_for_job_reports_a_state_once_however_often_it_is_polled():
    states = iter([job_body("running", 0)] * 3 + [job_body("running", 2)] * 2 + [job_body("succeeded", 4)])
    client = client_for(lambda request: httpx.Response(200, json=next(states)))
    seen = []
    client.wait_for_job("j1", poll_interval=0.25, timeout=60, progress=seen.append)
    assert [(j.status, j.progress.step) for j in seen] == [("running", 0), ("running", 2), ("succeeded", 4)]
    assert len(client.sleeps) == 5  # every poll happened; only the changes were reported


def test_async_wait_for_job_reports_a_state_once_too():
    states = iter([job_body("running", 1)] * 3 + [job_body("rejected", 4)])

    async def scenario() -> list[str]:
        http = httpx.AsyncClient(
            transport=httpx.MockTransport(lambda request: httpx.Response(200, json=next(states))), base_url="http://s"
        )
        client = AsyncLognnClient(http_client=http)

        async def no_sleep(seconds):
            pass

        client._sleep = no_sleep
        seen = []

        async def on_progress(job):
            seen.append(job.status)

        await client.wait_for_job("j1", poll_interval=0.1, progress=on_progress)
        await http.aclose()
        return seen

    assert asyncio.run(scenario()) == ["running", "rejected"]


def test_wait_for_job_times_out_with_the_last_state():
    client = client_for(lambda request: httpx.Response(200, json=job_body("running", 1)))
    with pytest.raises(WaitTimeout) as caught:
        client.wait_for_job("j1", poll_interval=0.01, timeout=0)
    assert caught.value.job.status == "running"


def test_base_url_without_injected_client_joins_paths():
    seen = []
    http = httpx.Client(transport=httpx.MockTransport(lambda r: seen.append(r) or httpx.Response(200, json={})))
    LognnClient(base_url="http://edge:9000/", http_client=http).health()
    assert str(seen[0].url) == "http://edge:9000/healthz"


def test_async_client_retries_and_waits():
    answers = iter(
        [
            httpx.Response(429, json=error_body("overloaded", "busy"), headers={"Retry-After": "1"}),
            httpx.Response(200, json=ANSWER),
            httpx.Response(200, json=job_body("running", 1)),
            httpx.Response(200, json=job_body("rejected", 4)),
        ]
    )

    async def scenario():
        http = httpx.AsyncClient(transport=httpx.MockTransport(lambda request: next(answers)), base_url="http://s")
        sleeps = []

        async def fake_sleep(seconds):
            sleeps.append(seconds)

        client = AsyncLognnClient(http_client=http, retries=1, sleep=fake_sleep, rng=lambda: 0.0)
        progress = []

        async def on_progress(job):
            progress.append(job.status)

        answer = await client.allocate(REQUEST)
        job = await client.wait_for_job("j1", poll_interval=0.1, progress=on_progress)
        await http.aclose()
        return answer, job, sleeps, progress

    answer, job, sleeps, progress = asyncio.run(scenario())
    assert answer.inference_ms == 1.7 and job.status == "rejected"
    assert sleeps == [1.0, 0.1] and progress == ["running", "rejected"]


def test_async_client_retries_a_refused_connection_and_raises_timeouts_as_timeout():
    handler, calls = refusing_then_answering(1)

    def timing_out(request: httpx.Request) -> httpx.Response:
        raise httpx.ReadTimeout("timed out", request=request)

    async def scenario():
        sleeps = []

        async def fake_sleep(seconds):
            sleeps.append(seconds)

        async with httpx.AsyncClient(transport=httpx.MockTransport(handler), base_url="http://s") as http:
            answer = await AsyncLognnClient(http_client=http, sleep=fake_sleep, rng=lambda: 0.5).allocate(REQUEST)
        async with httpx.AsyncClient(transport=httpx.MockTransport(timing_out), base_url="http://s") as http:
            with pytest.raises(Timeout):
                await AsyncLognnClient(http_client=http, sleep=fake_sleep, timeout=httpx.Timeout(1.0)).models()
        return answer, sleeps

    answer, sleeps = asyncio.run(scenario())
    assert answer.solver == "lognn" and len(calls) == 2 and sleeps == [0.25]


def test_async_client_maps_errors():
    async def scenario():
        http = httpx.AsyncClient(
            transport=httpx.MockTransport(
                lambda request: httpx.Response(404, json=error_body("not_found", "no job j9"))
            ),
            base_url="http://s",
        )
        async with AsyncLognnClient(http_client=http) as client:
            await client.get_job("j9")

    with pytest.raises(NotFound, match="no job j9"):
        asyncio.run(scenario())


def test_path_segments_are_escaped():
    seen = []
    client = client_for(lambda request: seen.append(request) or httpx.Response(200, json=job_body("running")))
    client.get_job("../models/1/activate")
    assert seen[0].url.raw_path == b"/finetune/..%2Fmodels%2F1%2Factivate"


@pytest.mark.live  # a python child
def test_the_client_package_never_imports_torch():
    import subprocess
    import sys

    code = (
        "import sys, clients, clients.cli, clients.simulate, argparse; "
        "clients.cli.register(argparse.ArgumentParser().add_subparsers()); "
        "sys.exit('torch' in sys.modules)"
    )
    assert subprocess.run([sys.executable, "-c", code], timeout=60).returncode == 0
