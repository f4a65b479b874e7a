import io
import json
import logging

from service.api.logs import JsonFormatter, RequestIdFilter, request_id_var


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
