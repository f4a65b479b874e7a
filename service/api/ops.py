"""The operations routes (docs/OPERATIONS.md): liveness, readiness and the Prometheus metrics."""

from __future__ import annotations

from fastapi import APIRouter, Depends, Response

from service.serving.runtime import Service

from .bodies import READ_ERRORS
from .deps import ServiceDep, read_guard
from .errors import ApiError
from .schemas import ErrorResponse, LivenessOut, ReadinessOut

router = APIRouter(tags=["operations"])

NOT_READY: dict[int | str, dict] = {
    503: {"model": ErrorResponse, "description": "the model is not loaded and warmed up yet; see Retry-After"}
}


@router.get("/healthz", response_model=LivenessOut)
async def healthz() -> dict:
    """Liveness: the process answers."""
    return {"status": "ok"}


@router.get("/readyz", response_model=ReadinessOut, responses=NOT_READY)
async def readyz(service: ServiceDep) -> dict:
    """Readiness: 503 until the model is loaded and warmed up. An overloaded service stays ready:
    admission refuses what it cannot take (429 with Retry-After) instead of leaving the load balancer."""
    _check_ready(service)
    return {"status": "ready", "model_version": service.model_version}


@router.head("/readyz", response_class=Response, responses=NOT_READY)
async def readyz_head(service: ServiceDep) -> Response:
    """Readiness for probes that send HEAD: 200 or 503, no body."""
    _check_ready(service)
    return Response()


@router.head("/healthz", response_class=Response)
async def healthz_head() -> Response:
    """Liveness for probes that send HEAD: 200, no body."""
    return Response()


def _check_ready(service: Service) -> None:
    if not service.ready:
        raise ApiError(503, service.not_ready_reason, headers={"Retry-After": str(service.settings.retry_after_s)})


METRICS_EXAMPLE = """# HELP lognn_ready 1 once the model is loaded and warmed up
# TYPE lognn_ready gauge
lognn_ready 1.0
"""


@router.get(
    "/metrics",
    response_class=Response,
    responses={
        **READ_ERRORS,
        200: {
            "description": "Prometheus text exposition format 0.0.4 (docs/OPERATIONS.md lists the series)",
            "content": {"text/plain": {"schema": {"type": "string"}, "example": METRICS_EXAMPLE}},
        },
    },
    dependencies=[Depends(read_guard("metrics"))],
)
async def metrics(service: ServiceDep) -> Response:
    """Prometheus text format (docs/OPERATIONS.md lists the series)."""
    return Response(service.metrics.render(), media_type=service.metrics.content_type)
