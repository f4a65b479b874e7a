"""The server's log stays one JSON object per line through start-up, traffic, a fine-tune and a
SIGTERM shutdown."""

from __future__ import annotations

import json

import pytest

from tests.conftest import fill_store, wait_until

from .app import dead_pid, start_live
from .soundness import base_cell

pytestmark = pytest.mark.live  # a real server


def test_every_log_line_from_start_to_sigterm_is_one_json_object(tmp_path):
    root = tmp_path / "model_store"
    fill_store(root)
    (root / "versions" / f".tmp-{dead_pid()}-leftover").mkdir()  # start-up logs its removal
    live = start_live(root, tmp_path / "server.log", {})
    try:
        with live.client() as http:
            assert http.post("/allocate", json=base_cell()).status_code == 200
            assert http.post("/allocate", json=base_cell(tasks=(1e308, 1e308))).status_code == 422
            assert http.post("/allocate", content=b"{", headers={"content-type": "application/json"}).status_code == 422
            assert http.get("/models").status_code == 200
    finally:
        live.stop()  # SIGTERM, then a bounded wait
    # The exit status on SIGTERM is the job-lifecycle tests' (tests/reliability/test_jobs_faults.py).
    assert live.process.poll() is not None
    messages = " | ".join(record["message"] for record in json_records(live.log()))
    assert "interrupted write" in messages
    assert "Shutting down" in messages or "shutdown" in messages.lower()


def test_a_fine_tune_and_a_sigterm_leave_no_line_that_is_not_json(tmp_path):
    """The whole log of a start, an iterative solve (its solver's processes start for it), a
    fine-tune job and a SIGTERM: no ``resource_tracker: ... leaked semaphore`` line, nor any
    other line that is not JSON."""
    root = tmp_path / "model_store"
    fill_store(root)
    live = start_live(root, tmp_path / "server.log", {"LOGNN_FINETUNE_MIN_HELD_OUT": "1"})
    try:
        with live.client() as http:
            assert http.post("/allocate", json=base_cell(solver="local-search")).status_code == 200
            cells = [base_cell(tasks=(0.5 + 0.1 * k, 0.7)) for k in range(6)]
            job = http.post("/finetune", json={"scenarios": cells, "steps": 3, "use_recent_traffic": False}).json()
            wait_until(
                lambda: http.get(job["status_url"]).json()["status"] not in ("queued", "running"), 180, "the job to end"
            )
    finally:
        live.stop()
    records = json_records(live.log())
    assert any(record["message"].startswith("fine-tune job") for record in records)


def json_records(log: str) -> list[dict]:
    """Every line of ``log`` as a JSON object with the log fields; fails on the first other line."""
    lines = [line for line in log.splitlines() if line.strip()]
    assert lines
    records = []
    for line in lines:
        try:
            record = json.loads(line)
        except ValueError:
            pytest.fail(f"a log line that is not JSON: {line!r}")
        assert isinstance(record, dict) and {"ts", "level", "logger", "message"} <= set(record), line
        records.append(record)
    return records
