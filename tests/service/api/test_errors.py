"""The one table from a lower layer's exception to its error answer (service/api/errors.py)."""

import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient

from model_store import CorruptVersion
from service.api.errors import ERROR_ANSWERS, ApiError, install_handlers, invalid
from service.infra.settings import Settings
from service.jobs import JobConflict, StoreUnwritable, TooFewScenarios, UnknownJob
from service.serving.runtime import WriterUnavailable


@pytest.fixture
def raising(tmp_path) -> TestClient:
    """``GET /raise/{version}?kind=<class name>`` raises that class of the table with the text "why"."""
    app = FastAPI()
    app.state.settings = Settings(model_store=tmp_path, retry_after_s=7)
    install_handlers(app)
    kinds = {kind.__name__: kind for kind in ERROR_ANSWERS}

    @app.get("/raise/{version}")
    async def raise_one(version: str, kind: str) -> None:
        raise kinds[kind]("why")

    return TestClient(app)


@pytest.mark.parametrize(
    "kind, status, code, message, retry_after",
    [
        (UnknownJob, 404, "not_found", "why", None),
        (StoreUnwritable, 503, "store_unwritable", "the model store cannot be written: why", "30"),
        (CorruptVersion, 409, "version_corrupt", "version 3 cannot be activated: why", None),
        (WriterUnavailable, 503, "no_writer", "why", "7"),
        (JobConflict, 409, "conflict", "a fine-tune job is already queued or running", "5"),
    ],
)
def test_an_exception_is_answered_as_its_table_entry_says(raising, kind, status, code, message, retry_after):
    answer = raising.get("/raise/3", params={"kind": kind.__name__})
    assert answer.status_code == status
    assert answer.json()["error"]["code"] == code
    assert answer.json()["error"]["message"].startswith(message)
    assert answer.headers.get("Retry-After") == retry_after


def test_an_entry_with_a_field_names_it_in_the_details(raising):
    answer = raising.get("/raise/3", params={"kind": TooFewScenarios.__name__})
    assert answer.status_code == 422
    assert answer.json()["error"]["details"] == [{"field": "scenarios", "message": "why"}]


@pytest.mark.parametrize(
    "problems, message",
    [
        ([("a", "a is wrong")], "a is wrong"),
        ([("a", "a is wrong"), ("b", "b is wrong")], "a is wrong (and 1 more problem)"),
        ([("a", "a is wrong"), ("b", "b is wrong"), ("c", "c is wrong")], "a is wrong (and 2 more problems)"),
    ],
)
def test_the_message_counts_the_other_problems_in_the_right_number(problems, message):
    assert invalid(problems).message == message


def test_details_name_a_field_or_are_empty_never_a_null_field():
    """One rule: an entry per field at fault; no field at fault, no entry."""
    mixed = invalid([(None, "the body is not valid JSON"), ("users[0].task_size", "users[0].task_size is required")])
    assert mixed.details == [{"field": "users[0].task_size", "message": "users[0].task_size is required"}]
    assert mixed.message == "the body is not valid JSON (and 1 more problem)"
    assert invalid([(None, "no solver found a feasible answer")], code="unanswerable").details == []
    assert ApiError(404, "no route", details=[{"field": None, "message": "no route"}]).details == []


def test_the_body_wide_errors_answer_with_empty_details(raising):
    """A route, a body that is not JSON and an unanswerable state all answer ``details: []``."""
    app = raising.app

    @app.post("/echo")
    async def echo(body: dict) -> dict:
        return body

    not_json = raising.post("/echo", content=b"{", headers={"content-type": "application/json"})
    no_route = raising.get("/nowhere")
    for answer in (not_json, no_route):
        assert answer.json()["error"]["details"] == [], answer.json()
    assert not_json.status_code == 422 and no_route.status_code == 404
