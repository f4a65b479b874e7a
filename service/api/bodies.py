"""Request bodies read by the routes themselves, and the error answers their OpenAPI declares.

Bodies are read by :func:`read_raw_body` and :func:`parse_body` rather than by FastAPI, so the
content type, the byte limit and strict JSON (no NaN or Infinity literals) are enforced before
any parsing, and every failure gets the error body of docs/API.md.
"""

from __future__ import annotations

from typing import TypeVar

from fastapi import Request
from pydantic import BaseModel, ValidationError

from service.infra.settings import Settings

from .errors import invalid, validation_problems
from .scenarios import bad_request
from .schemas import ErrorResponse

Body = TypeVar("Body", bound=BaseModel)

ERROR_MEANINGS = {
    401: "a token is configured and the request has none",
    403: "the bearer token is not the right one",
    404: "unknown job, or a pinned model_version the store has no good version of (model_version_not_found)",
    409: "conflicts with the service's state",
    413: "over the size limits",
    415: "the body is not application/json",
    422: "invalid input; details name every field",
    429: "too many requests in flight; see Retry-After",
    500: "a bug in the service; its log has the traceback under this answer's X-Request-ID",
    503: "no model is ready, the model store cannot be written, or (on a replica) no writer carried the request out; see Retry-After",
}


def errors(*statuses: int) -> dict[int | str, dict]:
    """OpenAPI ``responses`` for these error statuses, each with the error body."""
    return {status: {"model": ErrorResponse, "description": ERROR_MEANINGS[status]} for status in statuses}


READ_ERRORS = errors(401, 403)


async def read_raw_body(request: Request, settings: Settings) -> bytes:
    """The body's bytes: 413 over the byte limit (declared or streamed), 415 for a non-JSON type."""
    limit = settings.max_body_bytes
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > limit:
        raise bad_request(f"the body has {declared} bytes, the limit is {limit} bytes", status=413)
    chunks, size = [], 0
    async for chunk in request.stream():
        size += len(chunk)
        if size > limit:
            raise bad_request(f"the body exceeds the limit of {limit} bytes", status=413)
        chunks.append(chunk)
    content_type = request.headers.get("content-type", "")
    media_type = content_type.split(";")[0].strip().lower()
    if (size or content_type) and media_type != "application/json":
        raise bad_request(
            f"the body must be JSON with 'Content-Type: application/json', got {content_type or 'no content type'!r}",
            status=415,
        )
    return b"".join(chunks)


def parse_body(raw: bytes, model: type[Body], allow_empty: bool = False) -> Body:
    """Strict JSON (no NaN or Infinity literals) into ``model``; an empty body is ``{}`` if allowed."""
    if allow_empty and not raw:
        return model()
    try:
        return model.model_validate_json(raw)
    except ValidationError as error:
        raise invalid(validation_problems(error.errors())) from None
