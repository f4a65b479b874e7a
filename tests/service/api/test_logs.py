import io
import json
import logging
import sys
import threading
import warnings
from contextlib import contextmanager

import pytest

from service.api.app import log_start_up
from service.infra.logs import JsonFormatter, RequestIdFilter, configure_logging, request_id_var
from service.infra.settings import Settings
from tests.service.api.payloads import dense_body


@contextmanager
def json_lines(level: int = logging.INFO):
    """Every log line emitted meanwhile, through the service's own formatter and filter."""
    lines = io.StringIO()
    handler = logging.StreamHandler(lines)
    handler.setFormatter(JsonFormatter())
    handler.addFilter(RequestIdFilter())
    root = logging.getLogger()
    previous = root.level
    root.addHandler(handler)
    root.setLevel(level)
    records: list[dict] = []
    try:
        yield records
    finally:
        root.removeHandler(handler)
        root.setLevel(previous)
        records.extend(json.loads(line) for line in lines.getvalue().splitlines())


def test_log_lines_are_json_with_the_request_id_and_extra_fields():
    record = logging.LogRecord("service.access", logging.INFO, __file__, 1, "POST %s %d", ("/allocate", 200), None)
    record.duration_ms = 3.5
    token = request_id_var.set("req-42")
    try:
        RequestIdFilter().filter(record)
    finally:
        request_id_var.reset(token)
    line = json.loads(JsonFormatter().format(record))
    assert line["message"] == "POST /allocate 200"
    assert line["request_id"] == "req-42"
    assert line["duration_ms"] == 3.5
    assert line["level"] == "info" and line["logger"] == "service.access"


def test_every_line_of_a_request_carries_the_callers_request_id(client):
    from tests.service.api.payloads import dense_body

    lines = io.StringIO()
    handler = logging.StreamHandler(lines)
    handler.setFormatter(JsonFormatter())
    handler.addFilter(RequestIdFilter())
    root = logging.getLogger()
    level = root.level
    root.addHandler(handler)
    root.setLevel(logging.INFO)
    try:
        client.post("/allocate", json=dense_body(3, 2), headers={"X-Request-ID": "trace-7"})
        client.post("/models/99/activate", headers={"X-Request-ID": "trace-8"})
    finally:
        root.removeHandler(handler)
        root.setLevel(level)
    records = [json.loads(line) for line in lines.getvalue().splitlines()]
    access = [r for r in records if r["logger"] == "service.access"]
    assert [(r["request_id"], r["path"], r["status"]) for r in access] == [
        ("trace-7", "/allocate", 200),
        ("trace-8", "/models/99/activate", 404),
    ]
    assert access[0]["solver"] == "lognn" and access[0]["duration_ms"] > 0
    assert "error_code" not in access[0] and access[1]["error_code"] == "not_found"


def test_error_access_lines_carry_the_code(client):
    with json_lines() as records:
        client.post("/allocate", json={"users": []})
        client.post("/allocate", content=b"{}", headers={"Content-Type": "text/plain"})
    access = [r for r in records if r["logger"] == "service.access"]
    assert [(r["status"], r["error_code"]) for r in access] == [(422, "invalid_input"), (415, "unsupported_media_type")]


@pytest.mark.live  # a fine-tune job's process
def test_job_lines_carry_the_request_id_that_started_the_job(client):
    cells = [dense_body(4, 2, seed=k) for k in range(32)]  # the gate's held-out minimum: 8 of 32
    with json_lines() as records:
        started = client.post(
            "/finetune",
            json={"scenarios": cells, "steps": 1, "use_recent_traffic": False},
            headers={"X-Request-ID": "job-1"},
        )
        assert started.status_code == 202
        client.app.state.service.jobs.wait(started.json()["job_id"], timeout=120)
    job_lines = [r for r in records if r["logger"] == "service.jobs.runner"]
    assert len(job_lines) >= 2  # queued, then its outcome
    assert {r["request_id"] for r in job_lines} == {"job-1"}


def test_start_up_logs_the_settings_without_secrets_and_warns_off_loopback():
    with json_lines() as records:
        log_start_up(Settings(host="127.0.0.1", api_token="s3cret-a", admin_token="s3cret-b"))
        log_start_up(Settings(host="0.0.0.0"))
        log_start_up(Settings(host="10.0.0.5", api_token="s3cret-a"))
    text = json.dumps(records)
    assert "s3cret" not in text
    settings = [r["settings"] for r in records if r["message"] == "starting with these settings"]
    assert settings[0]["api_token"] == "set" and settings[1]["admin_token"] == "unset"
    assert settings[0]["max_users"] == 20_000 and settings[0]["host"] == "127.0.0.1"
    warnings_seen = [r for r in records if r["level"] == "warning"]
    assert len(warnings_seen) == 2
    assert "0.0.0.0 WITHOUT LOGNN_API_TOKEN AND LOGNN_ADMIN_TOKEN" in warnings_seen[0]["message"]
    assert warnings_seen[1]["unset_tokens"] == ["admin_token"]


def test_python_warnings_become_json_lines():
    root = logging.getLogger()
    saved = root.handlers[:], root.level
    hooks = sys.excepthook, threading.excepthook
    stream = io.StringIO()
    try:
        configure_logging("info")
        root.handlers[0].setStream(stream)
        with warnings.catch_warnings():
            warnings.simplefilter("always")
            warnings.warn("a stray warning", UserWarning, stacklevel=1)
    finally:
        logging.captureWarnings(False)
        sys.excepthook, threading.excepthook = hooks
        root.handlers[:], _ = saved
        root.setLevel(saved[1])
    [line] = [json.loads(text) for text in stream.getvalue().splitlines()]
    assert line["logger"] == "py.warnings" and "a stray warning" in line["message"]
