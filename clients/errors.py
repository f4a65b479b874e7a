"""The client's exception tree: every failure a caller can see is a :class:`LognnError`.

::

    LognnError
    ├── TransportError          the request never got an HTTP answer (refused, reset, timed out)
    ├── ResponseFormatError     a 2xx answer whose body does not match the contract (docs/API.md)
    ├── WaitTimeout             wait_for_job gave up before the job finished
    └── ApiError                the service answered with the error body of docs/API.md (or a bare 4xx/5xx)
        ├── ValidationError     422  invalid input
        ├── PayloadTooLarge     413  over the size limits
        ├── Unauthorized        401  missing or wrong bearer token
        ├── Forbidden           403  token lacks the right (e.g. an API token on an admin route)
        ├── NotFound            404  unknown job or version
        ├── Conflict            409  a fine-tune job is already running
        ├── Overloaded          429 / 503, carries ``retry_after`` seconds from ``Retry-After``
        └── ServerError         any other 5xx

An :class:`ApiError` carries the error body: ``status`` (HTTP code), ``code`` (the
machine-readable ``error.code``), ``message`` and ``details`` (the ``error.details`` list).
"""

from __future__ import annotations

from typing import Any


class LognnError(Exception):
    """Base of every error raised by :mod:`clients`."""


class TransportError(LognnError):
    """No HTTP answer: connection refused or reset, DNS failure, or a timeout."""


class ResponseFormatError(LognnError):
    """A successful answer that does not parse into the expected response model."""


class WaitTimeout(LognnError):
    """``wait_for_job`` ran out of time; ``job`` is the last state seen."""

    def __init__(self, message: str, job: Any = None) -> None:
        super().__init__(message)
        self.job = job


class ApiError(LognnError):
    """An HTTP error answer from the service."""

    def __init__(
        self, status: int, code: str, message: str, details: list[Any] | None = None, retry_after: float | None = None
    ) -> None:
        super().__init__(f"HTTP {status} {code}: {message}")
        self.status = status
        self.code = code
        self.message = message
        self.details = list(details or [])
        self.retry_after = retry_after


class ValidationError(ApiError):
    """422: the request is invalid; ``details`` names the fields."""


class PayloadTooLarge(ApiError):
    """413: more users, servers, links or body bytes than the service accepts."""


class Unauthorized(ApiError):
    """401: a bearer token is required and was missing or wrong."""


class Forbidden(ApiError):
    """403: the token is valid but not allowed on this route."""


class NotFound(ApiError):
    """404: unknown job id or model version."""


class Conflict(ApiError):
    """409: conflicts with the service state, e.g. a fine-tune job already running."""


class Overloaded(ApiError):
    """429 or 503: try again after ``retry_after`` seconds (None when the service gave none)."""


class ServerError(ApiError):
    """A 5xx other than 503."""


_BY_STATUS: dict[int, type[ApiError]] = {
    401: Unauthorized,
    403: Forbidden,
    404: NotFound,
    409: Conflict,
    413: PayloadTooLarge,
    422: ValidationError,
    429: Overloaded,
    503: Overloaded,
}


def error_class(status: int) -> type[ApiError]:
    """The exception type for an HTTP error status."""
    if status in _BY_STATUS:
        return _BY_STATUS[status]
    return ServerError if status >= 500 else ApiError
