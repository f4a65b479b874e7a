"""The model routes (docs/API.md): list the store's versions, show the serving one, activate one.

The store's and the runtime's exceptions are answered from :data:`service.api.errors.ERROR_ANSWERS`.
"""

from __future__ import annotations

from fastapi import APIRouter, Depends

from service.jobs import StoreUnwritable

from .bodies import READ_ERRORS, errors
from .deps import ServiceDep, read_guard, require_admin_token
from .errors import ApiError
from .schemas import ErrorResponse, ModelOut, ModelsOut

router = APIRouter(tags=["models"])


def _model_out(entry: dict, serving: str | None) -> dict:
    return {**entry, "serving": entry["version"] == serving}


@router.get("/models", response_model=ModelsOut, responses=READ_ERRORS, dependencies=[Depends(read_guard("models"))])
async def list_models(service: ServiceDep) -> dict:
    """Every version in the store with its metrics, lineage and health."""
    entries = await service.run(service.store.versions)
    serving = service.model_version
    return {
        "active": service.store.active_version(),
        "serving": serving,
        "versions": [_model_out(entry, serving) for entry in entries],
    }


@router.get(
    "/models/active",
    response_model=ModelOut,
    responses=errors(401, 403, 503),
    dependencies=[Depends(read_guard("models"))],
)
async def active_model(service: ServiceDep) -> dict:
    """The version answering /allocate (the store's pointer, or its fallback when that is corrupt)."""
    serving = service.model_version
    if serving is None:
        raise ApiError(
            503,
            f"no model is being served: {service.not_ready_reason}",
            headers={"Retry-After": str(service.settings.retry_after_s)},
        )
    entries = await service.run(service.store.versions)
    gone = {
        "version": serving,
        "active": False,
        "good": False,
        "lineage": [serving],
        "error": "the serving version is no longer in the store",
    }
    return _model_out(next((entry for entry in entries if entry["version"] == serving), gone), serving)


@router.post(
    "/models/{version}/activate",
    response_model=ModelOut,
    responses={
        **errors(401, 403, 404, 409, 503),
        409: {"model": ErrorResponse, "description": "the version is corrupt"},
        503: {
            "model": ErrorResponse,
            "description": "the model store cannot be written (store_unwritable), or on a replica the writer did not carry it out in time (no_writer)",
        },
    },
    dependencies=[Depends(require_admin_token)],
)
async def activate_model(version: str, service: ServiceDep) -> dict:
    """Roll back or forward to a stored version (no upload: only versions already in the store).
    On a replica the writer carries it out; the answer comes once this replica serves it."""
    try:
        if service.settings.is_replica:
            await service.activate_through_writer(version)
        else:
            await service.run(service.activate, version)
    except OSError as error:  # the pointer could not be written; the serving model is unchanged
        raise StoreUnwritable(f"{error.strerror or error}") from None
    entries = await service.run(service.store.versions)
    return next(_model_out(entry, version) for entry in entries if entry["version"] == version)
