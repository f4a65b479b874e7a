"""The client's models mirror the service's schemas: same request fields and defaults, and
every response field the client reads is one the service sends.

The client installs without the service (no torch), so it keeps its own copy; this test is
what keeps the two equal.
"""

import pytest

from clients import models as client
from service.api import schemas as service
from service.jobs.records import JobRecord, Progress, Validation

REQUESTS = [
    (client.User, service.UserIn),
    (client.Server, service.ServerIn),
    (client.Link, service.LinkIn),
    (client.Params, service.ParamsIn),
    (client.AllocateRequest, service.AllocateRequest),
    (client.WarmStart, service.WarmStartIn),
    (client.BatchRequest, service.BatchRequest),
    (client.FinetuneRequest, service.FinetuneRequest),
]
RESPONSES = [
    (client.LinkAllocation, service.AllocationOut),
    (client.UserDelay, service.UserDelayOut),
    (client.DelaySummary, service.DelaySummary),
    (client.AllocateResponse, service.AllocateResponse),
    (client.ErrorItem, service.ErrorResponse),
    (client.BatchResponse, service.BatchResponse),
    (client.FinetuneAccepted, service.FinetuneAccepted),
    (client.JobProgress, Progress),
    (client.JobValidation, Validation),
    (client.Job, JobRecord),
    (client.ModelVersion, service.ModelOut),
    (client.ModelList, service.ModelsOut),
]


def fields(model) -> set[str]:
    """A model's or a TypedDict's field names (the service's LinkIn is a TypedDict, for speed)."""
    return set(getattr(model, "model_fields", None) or model.__annotations__)


@pytest.mark.parametrize(("mine", "theirs"), REQUESTS, ids=lambda model: model.__name__)
def test_request_models_have_the_same_fields(mine, theirs):
    assert fields(mine) == fields(theirs)


@pytest.mark.parametrize(("mine", "theirs"), RESPONSES, ids=lambda model: model.__name__)
def test_response_models_read_only_fields_the_service_sends(mine, theirs):
    assert set(mine.model_fields) <= set(theirs.model_fields)


def test_physical_defaults_are_the_services():
    mine, theirs = client.Params(), service.ParamsIn()
    assert mine.model_dump() == theirs.model_dump()


def test_job_statuses_are_the_services():
    assert set(JobRecord.model_fields["status"].annotation.__args__) == client.JOB_STATUSES
