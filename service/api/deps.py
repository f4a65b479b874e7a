"""Typed dependencies of the routes: the settings, the service and the bearer-token guards."""

from __future__ import annotations

import hmac
from collections.abc import Callable
from typing import Annotated

from fastapi import Depends, Request

from service.runtime import Service
from service.settings import Settings

from .errors import ApiError


def get_settings(request: Request) -> Settings:
    settings: Settings = request.app.state.settings
    return settings


def get_service(request: Request) -> Service:
    service: Service = request.app.state.service
    return service


SettingsDep = Annotated[Settings, Depends(get_settings)]
ServiceDep = Annotated[Service, Depends(get_service)]


def _bearer_guard(kind: str) -> Callable[[Request, Settings], None]:
    def check(request: Request, settings: SettingsDep) -> None:
        expected = settings.api_token if kind == "api" else settings.admin_token
        if expected is None:
            return
        scheme, _, token = request.headers.get("authorization", "").partition(" ")
        if scheme.lower() != "bearer" or not token.strip():
            raise ApiError(
                401,
                f"this endpoint needs 'Authorization: Bearer <{kind} token>'",
                headers={"WWW-Authenticate": "Bearer"},
            )
        if not hmac.compare_digest(token.strip().encode(), expected.get_secret_value().encode()):
            raise ApiError(403, f"the bearer token is not the {kind} token")

    return check


require_api_token = _bearer_guard("api")
require_admin_token = _bearer_guard("admin")
