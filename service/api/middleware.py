"""The one ASGI middleware around every request: request id, X-Model-Version, metrics, access log.

It also turns an unhandled exception into the error body (500) itself, so even that
answer carries ``X-Model-Version`` and ``X-Request-ID``. An error answer's access line and
``lognn_http_errors_total`` carry its code, which the error handlers leave in the request state.
"""

from __future__ import annotations

import json
import logging
import re
import time
import uuid
from collections.abc import Callable

from starlette.routing import Match
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.infra.logs import request_id_var
from service.infra.metrics import Metrics

log = logging.getLogger("service.access")

_VALID_REQUEST_ID = re.compile(r"^[A-Za-z0-9._:-]{1,128}$")
# Answers that are not failures of the service, kept out of lognn_http_errors_total: readiness
# saying "not yet" while the model loads is what a starting service should say.
NOT_ERRORS = {("/readyz", "not_ready")}


class ServiceMiddleware:
    def __init__(self, app: ASGIApp, *, metrics: Metrics, model_version: Callable[[], str | None]) -> None:
        self.app = app
        self.metrics = metrics
        self.model_version = model_version

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        request_id = _incoming_request_id(scope) or uuid.uuid4().hex
        token = request_id_var.set(request_id)
        started = time.perf_counter()
        status: dict = {"code": 500, "sent": False, "error_code": None}

        async def send_with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                status["code"] = message["status"]
                status["sent"] = True
                headers = list(message.get("headers", []))
                # A route that knows which model answered (/allocate) sets the header itself.
                if not any(key.lower() == b"x-model-version" for key, _ in headers):
                    headers.append((b"x-model-version", (self.model_version() or "none").encode()))
                headers.append((b"x-request-id", request_id.encode()))
                message = {**message, "headers": headers}
            await send(message)

        self.metrics.in_flight.inc()
        try:
            await self.app(scope, receive, send_with_headers)
        except Exception:
            log.exception("unhandled error in %s %s", scope["method"], scope["path"])
            if status["sent"]:
                raise
            status["error_code"] = "internal_error"
            await _send_internal_error(send_with_headers)
        finally:
            self.metrics.in_flight.dec()
            self._record(scope, status["code"], status["error_code"], time.perf_counter() - started)
            request_id_var.reset(token)

    def _record(self, scope: Scope, status: int, error_code: str | None, elapsed: float) -> None:
        route_path = route_label(scope)
        state = scope.get("state") or {}
        solver, pipeline = state.get("solver") or "", state.get("pipeline") or ""
        error_code = error_code or state.get("error_code")
        self.metrics.request_latency.labels(route_path, scope["method"], solver, pipeline, str(status)).observe(elapsed)
        if status >= 400 and (route_path, error_code) not in NOT_ERRORS:
            self.metrics.errors.labels(route_path, str(status), error_code or "error").inc()
        fields = {
            "method": scope["method"],
            "path": scope["path"],
            "route": route_path,
            "status": status,
            "solver": solver or None,
            "duration_ms": round(elapsed * 1000, 3),
        }
        if pipeline:
            fields["pipeline"] = pipeline
        if status >= 400:
            fields["error_code"] = error_code
        log.info("%s %s %d", scope["method"], scope["path"], status, extra=fields)


def route_label(scope: Scope) -> str:
    """The route template the request matched, "unmatched" for none. FastAPI leaves its own
    routes in the scope; the others (/openapi.json, the static mounts) are matched again here,
    on the original path (a mount rewrites the scope's root path as it passes it on)."""
    route = scope.get("route")
    if route is None:
        probe = {"type": "http", "path": scope["path"], "root_path": "", "method": scope["method"]}
        routes = getattr(scope.get("router"), "routes", ())
        route = next((candidate for candidate in routes if candidate.matches(probe)[0] is Match.FULL), None)
    return getattr(route, "path_format", None) or "unmatched"


def _incoming_request_id(scope: Scope) -> str | None:
    for key, value in scope.get("headers", ()):
        if key == b"x-request-id":
            text = value.decode("latin-1")
            return text if _VALID_REQUEST_ID.match(text) else None
    return None


async def _send_internal_error(send: Send) -> None:
    body = json.dumps(
        {
            "error": {
                "code": "internal_error",
                "message": "internal server error; see the service log for this request id",
                "details": [],
            }
        }
    ).encode()
    await send(
        {
            "type": "http.response.start",
            "status": 500,
            "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())],
        }
    )
    await send({"type": "http.response.body", "body": body})
