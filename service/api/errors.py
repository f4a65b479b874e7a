"""The error body ``{"error": {"code", "message", "details"}}`` (docs/API.md) and the handlers that make it.

Every failure, from a pydantic location to an unknown route, leaves the service as this
one shape, so clients need a single parser. The exceptions of the layers below (jobs, the
store, the runtime) are answered from one table, :data:`ERROR_ANSWERS`, so a route lets them
rise instead of catching each. Each handler also leaves the code in the request's state, where
the middleware reads it for the access log and ``lognn_http_errors_total``.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Literal

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import ValidationError
from pydantic_core import ErrorDetails
from starlette.exceptions import HTTPException as StarletteHTTPException

from model_store import CorruptVersion, UnknownVersion
from service.core.wording import counted
from service.jobs import JobConflict, JobFinished, StoreUnwritable, TooFewScenarios, UnknownJob
from service.serving.runtime import WriterUnavailable

from .schemas import ErrorCode

log = logging.getLogger(__name__)

STATUS_CODES: dict[int, ErrorCode] = {
    400: "bad_request",
    401: "unauthorized",
    403: "forbidden",
    404: "not_found",
    405: "method_not_allowed",
    409: "conflict",
    413: "payload_too_large",
    415: "unsupported_media_type",
    422: "invalid_input",
    429: "overloaded",
    500: "internal_error",
    503: "not_ready",
}


class ApiError(Exception):
    """An error answer: HTTP status, machine code, human message, per-field details.

    The one rule of ``details``: an entry per request field at fault, each naming it; an error
    no field is at fault for (a token, a route, a job's state, malformed JSON, an unanswerable
    cell) has ``[]``. Entries without a field are dropped here, so no path can send
    ``{"field": null}``; the message still counts every problem.
    """

    def __init__(
        self,
        status: int,
        message: str,
        *,
        code: ErrorCode | None = None,
        details: Iterable[dict] = (),
        headers: dict[str, str] | None = None,
    ) -> None:
        super().__init__(message)
        self.status = status
        self.code: ErrorCode = code or status_code(status)
        self.message = message
        self.details = [detail for detail in details if detail.get("field") is not None]
        self.headers = headers or {}


def status_code(status: int) -> ErrorCode:
    """The code of an HTTP status that has no code of its own."""
    return STATUS_CODES.get(status, "bad_request" if status < 500 else "internal_error")


def invalid(problems: list[tuple[str | None, str]], status: int = 422, code: ErrorCode | None = None) -> ApiError:
    """One error for a list of ``(field, message)`` problems; the first one leads the message."""
    details = [{"field": field, "message": message} for field, message in problems]
    lead = problems[0][1]
    message = lead if len(problems) == 1 else f"{lead} (and {counted(len(problems) - 1, 'more problem')})"
    return ApiError(status, message, code=code, details=details)


def error_body(error: ApiError) -> dict:
    """The error body of ``error``."""
    return {"error": {"code": error.code, "message": error.message, "details": error.details}}


def error_response(error: ApiError, request: Request | None = None) -> JSONResponse:
    if request is not None:
        request.state.error_code = error.code
    return JSONResponse(error_body(error), status_code=error.status, headers=error.headers)


def field_path(location: Iterable[str | int]) -> str:
    """``("users", 2, "task_size")`` → ``users[2].task_size``."""
    path = ""
    for part in location:
        if isinstance(part, int):
            path += f"[{part}]"
        else:
            path += f".{part}" if path else str(part)
    return path


_PYDANTIC_MESSAGES = {
    "extra_forbidden": "is not a known field",
    "missing": "is required",
    "finite_number": "must be a finite number (NaN and Infinity are not allowed)",
}


def validation_problems(errors: Sequence[ErrorDetails], prefix: str = "") -> list[tuple[str | None, str]]:
    """pydantic errors → ``(field, message)`` pairs naming the field and the problem."""
    problems: list[tuple[str | None, str]] = []
    for error in errors:
        location = [part for part in error["loc"] if part != "body"]
        field = prefix + field_path(location) if location else (prefix.rstrip(".") or None)
        if error["type"] == "json_invalid":
            problems.append((None, f"the body is not valid JSON: {error['msg'].removeprefix('Invalid JSON: ')}"))
            continue
        problem = _PYDANTIC_MESSAGES.get(error["type"]) or error["msg"].replace("Input should be", "must be")
        if error["type"] not in _PYDANTIC_MESSAGES and isinstance(error.get("input"), (int, float, str, bool)):
            shown = repr(error["input"])
            problem += f", got {shown if len(shown) <= 60 else shown[:57] + '...'}"
        problems.append((field, f"{field} {problem}" if field else f"the body {problem}"))
    return problems


@dataclass(frozen=True)
class ErrorAnswer:
    """How an exception of a layer below is answered.

    ``message`` is a template: ``{error}`` is the exception's text, any other name a path
    parameter of the route. ``code`` None is the status's own code. ``field``, when set, is the
    request field the details name. ``retry_after`` is the Retry-After header in seconds,
    ``"configured"`` for LOGNN_RETRY_AFTER_S, None for none.
    """

    status: int
    code: ErrorCode | None = None
    message: str = "{error}"
    field: str | None = None
    retry_after: int | Literal["configured"] | None = None


ERROR_ANSWERS: dict[type[Exception], ErrorAnswer] = {
    TooFewScenarios: ErrorAnswer(422, field="scenarios"),
    UnknownJob: ErrorAnswer(404),
    JobFinished: ErrorAnswer(409),
    # The same words whichever check found the other job (the route's early one or submit's).
    JobConflict: ErrorAnswer(
        409,
        message="a fine-tune job is already queued or running; one job runs at a time, retry when it has finished",
        retry_after=5,
    ),
    StoreUnwritable: ErrorAnswer(
        503, "store_unwritable", message="the model store cannot be written: {error}", retry_after=30
    ),
    UnknownVersion: ErrorAnswer(404),
    # Only activation loads a version on request; listing reports a corrupt one instead.
    CorruptVersion: ErrorAnswer(409, "version_corrupt", message="version {version} cannot be activated: {error}"),
    WriterUnavailable: ErrorAnswer(503, "no_writer", retry_after="configured"),
}


def answer_to(error: Exception, request: Request) -> ApiError:
    """The error answer of ``error``, an instance of a class of :data:`ERROR_ANSWERS` (or of a subclass)."""
    answer = next(ERROR_ANSWERS[kind] for kind in type(error).__mro__ if kind in ERROR_ANSWERS)
    headers: dict[str, str] = {}
    if answer.retry_after is not None:
        seconds = request.app.state.settings.retry_after_s if answer.retry_after == "configured" else answer.retry_after
        headers["Retry-After"] = str(seconds)
    message = answer.message.format(error=error, **request.path_params)
    details = [] if answer.field is None else [{"field": answer.field, "message": message}]
    return ApiError(answer.status, message, code=answer.code, details=details, headers=headers)


def install_handlers(app: FastAPI) -> None:
    async def _answer(request: Request, error: Exception) -> JSONResponse:
        return error_response(answer_to(error, request), request)

    for kind in ERROR_ANSWERS:
        app.add_exception_handler(kind, _answer)

    @app.exception_handler(ApiError)
    async def _api_error(request: Request, error: ApiError) -> JSONResponse:
        return error_response(error, request)

    @app.exception_handler(RequestValidationError)
    async def _request_validation(request: Request, error: RequestValidationError) -> JSONResponse:
        return error_response(invalid(validation_problems(list(error.errors()))), request)

    @app.exception_handler(ValidationError)
    async def _validation(request: Request, error: ValidationError) -> JSONResponse:
        return error_response(invalid(validation_problems(error.errors())), request)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, error: StarletteHTTPException) -> JSONResponse:
        message = error.detail if isinstance(error.detail, str) else status_code(error.status_code)
        if error.status_code == 404 and message == "Not Found":
            message = f"no route {request.method} {request.url.path}"
        return error_response(ApiError(error.status_code, message, headers=dict(error.headers or {})), request)
