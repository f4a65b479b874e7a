"""The client's exception tree: every failure a caller can see is a :class:`LognnError`.

::

    LognnError
    ├── TransportError          the request never got an HTTP answer (refused, reset, DNS)
    │   └── Timeout             it timed out (connect, read, write, or waiting for a connection)
    ├── ResponseFormatError     a 2xx answer whose body does not match the contract (docs/API.md)
    ├── WaitTimeout             wait_for_job gave up before the job finished
    └── ApiError                the service answered with the error body of docs/API.md (or a bare 4xx/5xx)
        ├── InvalidRequest      422 invalid input, or the same refusal found before sending
        ├── PayloadTooLarge     413  over the size limits
        ├── Unauthorized        401  missing or wrong bearer token
        ├── Forbidden           403  token lacks the right (e.g. an API token on an admin route)
        ├── NotFound            404  unknown job or version
        ├── Conflict            409  a fine-tune job is already running
        ├── Unavailable         429 / 503: not now; carries ``retry_after`` seconds from ``Retry-After``
        │   ├── Overloaded      429, or 503 while not ready or overloaded
        │   ├── StoreUnwritable 503 ``store_unwritable``: the model store is read-only or full
        │   └── NoWriter        503 ``no_writer``: a replica with no live ``lognn trainer``
        └── ServerError         any other 5xx

An :class:`ApiError` carries the error body: ``status`` (HTTP code), ``code`` (the
machine-readable ``error.code``), ``message`` and ``details`` (the ``error.details`` list).
"""

from __future__ import annotations

from typing import Any


class LognnError(Exception):
    """Base of every error raised by :mod:`clients`."""


class TransportError(LognnError):
    """No HTTP answer: connection refused or reset, DNS failure, or a timeout.

    ``sent`` is False when the request certainly never reached the service (the connection
    was not made), so resending it cannot repeat its effect.
    """

    def __init__(self, message: str, *, sent: bool) -> None:
        super().__init__(message)
        self.sent = sent


class Timeout(TransportError):
    """The request ran past the client's ``timeout`` (a float or an ``httpx.Timeout``)."""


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


class InvalidRequest(ApiError, ValueError):
    """422: the request is invalid; ``details`` names the fields (``{"field", "message"}``).

    Also raised before anything is sent, by a request model built with a misspelt or missing
    field and by a cell with neither ``channel_gains`` nor ``links``: then ``sent`` is False,
    and ``status``, ``code`` and ``details`` are the ones the service would have answered.
    """

    def __init__(
        self,
        status: int,
        code: str,
        message: str,
        details: list[Any] | None = None,
        retry_after: float | None = None,
        *,
        sent: bool = True,
    ) -> None:
        super().__init__(status, code, message, details, retry_after)
        self.sent = sent
        if not sent:
            self.args = (f"invalid request, not sent: {message}",)

    @classmethod
    def before_sending(cls, problems: list[tuple[str | None, str]]) -> InvalidRequest:
        """The refusal of ``(field, message)`` problems found on the caller's side."""
        lead = problems[0][1]
        message = lead if len(problems) == 1 else f"{lead} (and {len(problems) - 1} more)"
        details = [{"field": field, "message": problem} for field, problem in problems]
        return cls(422, "invalid_input", message, details, sent=False)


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


class Unavailable(ApiError):
    """429 or 503: the service did nothing; try again after ``retry_after`` seconds (None when
    the service gave none). The client retries these itself before raising them."""


class Overloaded(Unavailable):
    """429, or 503 while the service is not ready or every slot is busy."""


class StoreUnwritable(Unavailable):
    """503 ``store_unwritable``: a fine-tune or activation on a read-only or full model store."""


class NoWriter(Unavailable):
    """503 ``no_writer``: on a replica, no live ``lognn trainer`` took the fine-tune or activation."""


class ServerError(ApiError):
    """A 5xx other than 503."""


_BY_STATUS: dict[int, type[ApiError]] = {
    401: Unauthorized,
    403: Forbidden,
    404: NotFound,
    409: Conflict,
    413: PayloadTooLarge,
    422: InvalidRequest,
    429: Overloaded,
    503: Overloaded,
}
_BY_CODE: dict[str, type[ApiError]] = {"store_unwritable": StoreUnwritable, "no_writer": NoWriter}


def error_class(status: int, code: str = "") -> type[ApiError]:
    """The exception type for an HTTP error status and the body's ``error.code``."""
    if status == 503 and code in _BY_CODE:
        return _BY_CODE[code]
    if status in _BY_STATUS:
        return _BY_STATUS[status]
    return ServerError if status >= 500 else ApiError
