"""The fine-tune routes (docs/API.md): start a job, follow it, cancel it.

A job's spec is built by :func:`service.jobs.finetune_spec`; the exceptions of the jobs and
the runtime are answered from :data:`service.api.errors.ERROR_ANSWERS`.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, Query, Request, Response
from fastapi.responses import JSONResponse

from service.cluster.lease import writer_alive
from service.infra.settings import Settings
from service.jobs import JobConflict, JobRecord, JobSpec, finetune_spec
from service.serving.runtime import Service, WriterUnavailable

from .bodies import errors, parse_body, read_raw_body
from .deps import ServiceDep, require_admin_token
from .errors import ApiError, invalid
from .scenarios import read_scenario
from .schemas import ErrorResponse, FinetuneAccepted, FinetuneRequest, JobsOut

router = APIRouter(tags=["finetune"], dependencies=[Depends(require_admin_token)])


@router.post(
    "/finetune",
    status_code=202,
    response_model=FinetuneAccepted,
    responses={
        **errors(401, 403, 413, 415, 422, 409, 503),
        409: {"model": ErrorResponse, "description": "a job is already queued or running"},
    },
    openapi_extra={
        "requestBody": {
            "required": False,
            "content": {"application/json": {"schema": {"$ref": "#/components/schemas/FinetuneRequest"}}},
        }
    },
)
async def start_finetune(request: Request, service: ServiceDep) -> Response:
    """Fine-tune a copy of the serving model in the background; publish it only if no worse."""
    raw = await read_raw_body(request, service.settings)
    if service.settings.is_replica and not writer_alive(service.settings.model_store):
        raise WriterUnavailable(
            "no trainer holds the writer lease; start `lognn trainer` (fine-tunes and activations of replicas "
            "are carried out by it)"
        )
    if service.jobs.busy():
        raise JobConflict()
    spec = await service.run(_job_spec, service, raw)
    record = service.jobs.submit(spec)
    url = f"/finetune/{record.job_id}"
    return JSONResponse({"job_id": record.job_id, "status_url": url}, status_code=202, headers={"Location": url})


def _job_spec(service: Service, raw: bytes) -> JobSpec:
    """Validate a /finetune body and gather its scenarios (on a solver thread: there may be many)."""
    settings = service.settings
    body = parse_body(raw, FinetuneRequest, allow_empty=True)
    _check_limits(body, settings)
    serving = service.serving
    if serving is None or not service.ready:
        raise ApiError(
            503,
            f"no model to fine-tune: {service.not_ready_reason}",
            headers={"Retry-After": str(settings.retry_after_s)},
        )
    from_body = [read_scenario(s, settings, prefix=f"scenarios[{k}].").scenario for k, s in enumerate(body.scenarios)]
    from_traffic, sources = (
        service.traffic_for_finetune(settings.finetune_max_scenarios) if body.use_recent_traffic else ([], {})
    )
    return finetune_spec(
        settings,
        serving.version,
        from_body,
        from_traffic,
        sources,
        steps=body.steps,
        learning_rate=body.learning_rate,
        seed=body.seed,
    )


def _check_limits(body: FinetuneRequest, settings: Settings) -> None:
    """422 for too many steps, 413 for too many scenarios (before any scenario is read)."""
    if body.steps > settings.finetune_max_steps:
        raise invalid([("steps", f"steps {body.steps} exceeds the limit {settings.finetune_max_steps}")])
    if len(body.scenarios) > settings.finetune_max_scenarios:
        message = f"scenarios has {len(body.scenarios)} entries, the limit is {settings.finetune_max_scenarios}"
        raise invalid([("scenarios", message)], status=413)


@router.get("/finetune", response_model=JobsOut, responses=errors(401, 403))
async def list_finetunes(
    service: ServiceDep, limit: Annotated[int, Query(ge=1, le=100, description="how many of the newest jobs")] = 20
) -> dict:
    """The newest fine-tune jobs with their progress and the publish gate's figures and reason."""
    return {"jobs": await service.run(service.jobs.recent, limit)}


@router.get("/finetune/{job_id}", response_model=JobRecord, responses=errors(401, 403, 404))
async def finetune_status(job_id: str, service: ServiceDep) -> JobRecord:
    """Status, progress, loss per step and held-out validation of one job."""
    return service.jobs.get(job_id)


@router.delete("/finetune/{job_id}", response_model=JobRecord, responses=errors(401, 403, 404, 409))
async def cancel_finetune(job_id: str, service: ServiceDep) -> JobRecord:
    """Ask a queued or running job to stop; it ends ``cancelled`` and publishes nothing."""
    return service.jobs.cancel(job_id)
