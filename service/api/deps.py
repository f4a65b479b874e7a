"""Typed dependencies of the routes: the settings, the service and the bearer-token guards.

Every dependency is a coroutine: FastAPI runs a plain function dependency on its thread pool,
and the three of /allocate cost 1.2 ms of thread hops at 90x30 (docs/BENCHMARKS.md).

The guards are FastAPI security dependencies (``HTTPBearer``), so /openapi.json declares the
two bearer schemes on the routes they protect and /docs has an Authorize button; the checks
themselves are ours, to answer 401 and 403 in the service's error body.
"""

from __future__ import annotations

import hmac
from collections.abc import Callable, Coroutine
from typing import Annotated, Any

from fastapi import Depends, Request, Security
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from pydantic import SecretStr

from service.infra.settings import Settings
from service.serving.runtime import Service

from .errors import ApiError

API_SCHEME = HTTPBearer(
    scheme_name="apiToken",
    description="LOGNN_API_TOKEN: /allocate, and the read routes (/models, /metrics) unless they are public",
    auto_error=False,
)
ADMIN_SCHEME = HTTPBearer(
    scheme_name="adminToken",
    description="LOGNN_ADMIN_TOKEN: /finetune, job status and cancellation, activation; also opens the read routes",
    auto_error=False,
)


async def get_settings(request: Request) -> Settings:
    settings: Settings = request.app.state.settings
    return settings


async def get_service(request: Request) -> Service:
    service: Service = request.app.state.service
    return service


SettingsDep = Annotated[Settings, Depends(get_settings)]
ServiceDep = Annotated[Service, Depends(get_service)]
Credentials = HTTPAuthorizationCredentials | None


def _matches(credentials: Credentials, token: SecretStr | None) -> bool:
    return (
        token is not None
        and credentials is not None
        and hmac.compare_digest(credentials.credentials.strip().encode(), token.get_secret_value().encode())
    )


def _check(credentials: Credentials, accepted: list[SecretStr], kind: str) -> None:
    """401 without a bearer token, 403 when it is none of ``accepted``."""
    if credentials is None or not credentials.credentials.strip():
        raise ApiError(
            401, f"this endpoint needs 'Authorization: Bearer <{kind} token>'", headers={"WWW-Authenticate": "Bearer"}
        )
    if not any(_matches(credentials, token) for token in accepted):
        raise ApiError(403, f"the bearer token is not the {kind} token")


async def require_api_token(settings: SettingsDep, credentials: Annotated[Credentials, Security(API_SCHEME)]) -> None:
    if settings.api_token is not None:
        _check(credentials, [settings.api_token], "api")


async def require_admin_token(
    settings: SettingsDep, credentials: Annotated[Credentials, Security(ADMIN_SCHEME)]
) -> None:
    if settings.admin_token is not None:
        _check(credentials, [settings.admin_token], "admin")


def read_guard(route: str) -> Callable[..., Coroutine[Any, Any, None]]:
    """The guard of a read route (``models`` or ``metrics``): open when no token is set or the
    route is listed in ``LOGNN_PUBLIC_ROUTES``; otherwise the API or the admin token."""

    async def check(
        settings: SettingsDep,
        api: Annotated[Credentials, Security(API_SCHEME)],
        admin: Annotated[Credentials, Security(ADMIN_SCHEME)],
    ) -> None:
        accepted = [token for token in (settings.api_token, settings.admin_token) if token is not None]
        if accepted and route not in settings.public_routes:
            _check(api or admin, accepted, "api or admin")

    return check
