"""Sync and async HTTP clients for the LOGNN allocation service (docs/API.md).

Both clients share one description of every endpoint (:class:`_Call`) and one error and
retry policy (:class:`_Policy`); they differ only in how they wait and send. A request is
resent up to ``retries`` times when nothing came of it: a connection that could not be made,
or a 429 or 503 answer (the service did nothing). An idempotent request is also resent when
the connection broke after it went out. Each wait is what ``Retry-After`` says plus jitter,
else an exponential backoff with full jitter; a ``Retry-After`` longer than ``max_backoff`` is
not waited out but raised, carrying it.
"""

from __future__ import annotations

import inspect
import math
import random
import time
from collections.abc import Awaitable, Callable, Mapping
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import TYPE_CHECKING, Any, Generic, TypeAlias, TypeVar
from urllib.parse import quote

import httpx

from clients.defaults import DEFAULT_BASE_URL, DEFAULT_TIMEOUT_S
from clients.errors import (
    ApiError,
    InvalidRequest,
    ResponseFormatError,
    Timeout,
    TransportError,
    Unavailable,
    WaitTimeout,
    error_class,
)

# The models are imported on first use: ``lognn health`` needs none of them, nor pydantic.
if TYPE_CHECKING:
    from clients.health import Health
    from clients.models import (
        AllocateRequest,
        AllocateResponse,
        BatchRequest,
        BatchResponse,
        FinetuneAccepted,
        FinetuneRequest,
        Job,
        ModelList,
        ModelVersion,
        WarmStart,
    )

T = TypeVar("T")
# Aliases as strings: the models they name are imported on first use.
ProgressCallback: TypeAlias = "Callable[[Job], Any]"
TimeoutOption = float | httpx.Timeout
# The request never reached the service, so resending it cannot repeat its effect.
NOT_SENT = (httpx.ConnectError, httpx.ConnectTimeout, httpx.PoolTimeout)
# The connection broke after the request went out: resent only when repeating it is harmless.
BROKEN_AFTER_SENDING = (httpx.ReadError, httpx.WriteError, httpx.RemoteProtocolError)


@dataclass(frozen=True)
class _Call(Generic[T]):
    """One HTTP exchange: what to send, and how to read a successful answer."""

    method: str
    path: str
    parse: Callable[[httpx.Response], T]
    json: Any = None
    admin: bool = False
    # Statuses handed to ``parse`` instead of raised, e.g. /readyz's 503 "not ready yet".
    passthrough: frozenset[int] = field(default_factory=frozenset)
    retry: bool = True
    # False where a second copy would act twice (a second fine-tune job).
    idempotent: bool = True


def _json(response: httpx.Response) -> Any:
    try:
        return response.json()
    except ValueError as exc:
        raise ResponseFormatError(
            f"{response.request.method} {response.request.url.path}: answer is not JSON: {response.text[:200]!r}"
        ) from exc


def _model(name: str) -> Callable[[httpx.Response], Any]:
    """A parser of the answer into the model of :mod:`clients.models` named ``name`` (imported
    when an answer comes, not with the client)."""

    def parse(response: httpx.Response) -> Any:
        import pydantic

        from clients import models

        model: type[pydantic.BaseModel] = getattr(models, name)
        try:
            return model.model_validate(_json(response))
        except pydantic.ValidationError as exc:
            raise ResponseFormatError(f"{response.request.url.path}: unexpected {model.__name__} body: {exc}") from exc

    return parse


def health_fields(response: httpx.Response) -> dict[str, Any]:
    """The fields of :class:`Health` from a health body, or from the error body that /readyz
    sends while not ready (``lognn health`` prints them without building the model)."""
    try:
        body = response.json()
    except ValueError:
        body = {"detail": response.text[:500]}
    if not isinstance(body, dict):
        body = {"detail": str(body)[:500]}
    if isinstance(body.get("error"), dict):
        body = {"status": body["error"].get("code"), "detail": body["error"].get("message")}
    status, version, detail = body.get("status"), body.get("model_version"), body.get("detail")
    return {
        "ok": response.is_success,
        "status_code": response.status_code,
        "status": str(status or ""),
        "model_version": None if version is None else str(version),
        "detail": None if detail is None else str(detail),
    }


def _health(response: httpx.Response) -> Health:
    from clients.health import Health

    return Health(**health_fields(response))


def retry_after_seconds(value: str | None) -> float | None:
    """``Retry-After`` as seconds: either delta-seconds or an HTTP date."""
    if not value:
        return None
    try:
        seconds = float(value)
    except ValueError:
        try:
            import email.utils

            when = email.utils.parsedate_to_datetime(value)
        except (TypeError, ValueError):
            return None
        seconds = (when - datetime.now(UTC)).total_seconds()
    return max(seconds, 0.0) if math.isfinite(seconds) else None


def error_from_response(response: httpx.Response) -> ApiError:
    """Build the typed error for a 4xx/5xx answer, reading the error body when there is one."""
    code, message = f"http_{response.status_code}", response.reason_phrase or "error"
    details: list[dict] = []
    try:
        body = response.json()
    except ValueError:
        body = None
        message = response.text.strip()[:500] or message
    if isinstance(body, dict) and isinstance(body.get("error"), dict):
        error = body["error"]
        code = str(error.get("code", code))
        message = str(error.get("message", message))
        details = error.get("details") or []
    elif isinstance(body, dict) and "detail" in body:
        message = str(body["detail"])
    return error_class(response.status_code, code)(
        response.status_code,
        code,
        message,
        details if isinstance(details, list) else [details],
        retry_after=retry_after_seconds(response.headers.get("Retry-After")),
    )


def transport_error(call: _Call[Any], failure: httpx.TransportError) -> TransportError:
    """httpx's failure as the client's: a :class:`Timeout` for any timeout."""
    kind = Timeout if isinstance(failure, httpx.TimeoutException) else TransportError
    return kind(f"{call.method} {call.path}: {failure!r}", sent=not isinstance(failure, NOT_SENT))


@dataclass(frozen=True)
class _Policy:
    """Where to send, which token to present and when to retry."""

    base_url: str | None
    token: str | None
    admin_token: str | None
    retries: int
    backoff: float
    max_backoff: float
    # Draws in [0, 1) for the jitter.
    rng: Callable[[], float]

    def url(self, path: str) -> str:
        return f"{self.base_url.rstrip('/')}{path}" if self.base_url else path

    def headers(self, call: _Call[Any]) -> dict[str, str]:
        token = (self.admin_token or self.token) if call.admin else self.token
        headers = {"Accept": "application/json"}
        if token:
            headers["Authorization"] = f"Bearer {token}"
        return headers

    def result(self, call: _Call[T], response: httpx.Response) -> T:
        if response.is_success or response.status_code in call.passthrough:
            return call.parse(response)
        raise error_from_response(response)

    def retry_delay(self, call: _Call[Any], attempt: int, failure: Exception) -> float | None:
        """Seconds to wait before resending after ``failure`` of try ``attempt`` (from 0), or
        None to raise it."""
        if not (call.retry and attempt < self.retries and self._resendable(call, failure)):
            return None
        retry_after = failure.retry_after if isinstance(failure, Unavailable) else None
        if retry_after is None:
            return self.rng() * min(self.max_backoff, self.backoff * 2**attempt)
        if retry_after > self.max_backoff:
            return None
        # Clients told the same Retry-After come back spread over ``backoff`` seconds.
        return retry_after + self.rng() * self.backoff

    @staticmethod
    def _resendable(call: _Call[Any], failure: Exception) -> bool:
        if isinstance(failure, (Unavailable, *NOT_SENT)):
            return True
        return call.idempotent and isinstance(failure, BROKEN_AFTER_SENDING)


CellRequest: TypeAlias = "AllocateRequest | Mapping[str, Any]"
WarmStartHints: TypeAlias = "list[WarmStart] | list[dict[str, Any]] | Mapping[str, str | None]"


@dataclass(frozen=True)
class CellOptions:
    """Per-call overrides of a cell's ``solver``, ``model_version``, ``time_budget_ms`` and
    ``warm_start`` (None leaves the request's own)."""

    solver: str | None = None
    model_version: str | None = None
    time_budget_ms: float | None = None
    warm_start: WarmStartHints | None = None

    def apply(self, request: CellRequest, path: str | None = None) -> dict[str, Any]:
        """The body of ``request`` (at ``path`` in a batch) with these overrides."""
        from clients import models

        if isinstance(request, models.AllocateRequest):
            body = request.body()
        else:
            body = dict(request)
            problem = models.cell_form_problem(body.get("channel_gains") is not None, body.get("links") is not None)
            if problem:
                raise InvalidRequest.before_sending([(path, f"{path} {problem}" if path else problem)])
        for name in ("solver", "model_version", "time_budget_ms"):
            if getattr(self, name) is not None:
                body[name] = getattr(self, name)
        if self.warm_start is not None:
            body["warm_start"] = warm_start_body(self.warm_start)
        return body


def warm_start_body(hints: WarmStartHints) -> list[dict[str, Any]]:
    """A warm start as JSON: ``WarmStart`` items, dicts, or a ``{user: server or None}`` mapping
    (for instance :meth:`AllocateResponse.association` of the previous slot)."""
    if isinstance(hints, Mapping):
        return [{"user": user, "server": server} for user, server in hints.items()]
    from clients.models import WarmStart

    return [hint.model_dump(mode="json") if isinstance(hint, WarmStart) else dict(hint) for hint in hints]


def _allocate(request: CellRequest, options: CellOptions) -> _Call[AllocateResponse]:
    return _Call("POST", "/allocate", _model("AllocateResponse"), json=options.apply(request))


def _allocate_batch(cells: BatchRequest | list[CellRequest], options: CellOptions) -> _Call[BatchResponse]:
    from clients.models import BatchRequest

    items: list[CellRequest] = list(cells.cells) if isinstance(cells, BatchRequest) else list(cells)
    return _Call(
        "POST",
        "/allocate/batch",
        _model("BatchResponse"),
        json={"cells": [options.apply(c, f"cells[{k}]") for k, c in enumerate(items)]},
    )


def _finetune(request: FinetuneRequest | Mapping[str, Any] | None) -> _Call[FinetuneAccepted]:
    if request is None:
        body: dict[str, Any] = {}
    else:
        from clients.models import FinetuneRequest

        body = request.body() if isinstance(request, FinetuneRequest) else dict(request)
    return _Call("POST", "/finetune", _model("FinetuneAccepted"), json=body, admin=True, idempotent=False)


def _get_job(job_id: str) -> _Call[Job]:
    return _Call("GET", f"/finetune/{quote(job_id, safe='')}", _model("Job"), admin=True)


def _cancel_job(job_id: str) -> _Call[Job]:
    return _Call("DELETE", f"/finetune/{quote(job_id, safe='')}", _model("Job"), admin=True)


def _models() -> _Call[ModelList]:
    return _Call("GET", "/models", _model("ModelList"))


def _active_model() -> _Call[ModelVersion]:
    return _Call("GET", "/models/active", _model("ModelVersion"))


def _activate(version: str) -> _Call[ModelVersion]:
    return _Call("POST", f"/models/{quote(version, safe='')}/activate", _model("ModelVersion"), admin=True)


def _health_call(path: str) -> _Call[Health]:
    return _Call("GET", path, _health, passthrough=frozenset({503}), retry=False)


def health_fields_call(path: str) -> _Call[dict[str, Any]]:
    """``GET path`` (/healthz or /readyz) as :func:`health_fields`, for ``lognn health``."""
    return _Call("GET", path, health_fields, passthrough=frozenset({503}), retry=False)


def _metrics() -> _Call[str]:
    return _Call("GET", "/metrics", lambda response: response.text)


class _Base:
    def __init__(
        self,
        *,
        base_url: str | None,
        token: str | None,
        admin_token: str | None,
        timeout: TimeoutOption | None,
        retries: int,
        backoff: float,
        max_backoff: float,
        rng: Callable[[], float],
        injected: bool,
    ) -> None:
        if retries < 0:
            raise ValueError("retries must be >= 0")
        # An injected client keeps its own base_url unless the caller gives one.
        url = base_url if base_url is not None or injected else DEFAULT_BASE_URL
        self._policy = _Policy(url, token, admin_token, retries, backoff, max_backoff, rng)
        # Given, ``timeout`` applies to every request, an injected client's too; else a client
        # made here has DEFAULT_TIMEOUT_S and an injected one its own.
        self._request_options: dict[str, Any] = {} if timeout is None else {"timeout": timeout}

    def _request_arguments(self, call: _Call[Any]) -> dict[str, Any]:
        headers = self._policy.headers(call)
        return {"json": call.json, "headers": headers, **self._request_options}


class LognnClient(_Base):
    """Blocking client. Use as a context manager, or call :meth:`close`.

    ``token`` is sent as a bearer token on /allocate and the read-only routes;
    ``admin_token`` (falling back to ``token``) on /finetune, job status and cancellation,
    and activation. ``timeout`` (seconds, or an ``httpx.Timeout`` for connect, read, write and
    pool apart) bounds each request; an injected ``http_client`` keeps its own timeouts unless
    it is given and, if ``base_url`` is not given, its own base URL. ``sleep`` and ``rng`` (draws
    in [0, 1) for the jitter) are the waits' clock and dice, for tests.
    """

    def __init__(
        self,
        *,
        base_url: str | None = None,
        token: str | None = None,
        admin_token: str | None = None,
        timeout: TimeoutOption | None = None,
        retries: int = 3,
        backoff: float = 0.5,
        max_backoff: float = 10.0,
        http_client: httpx.Client | None = None,
        sleep: Callable[[float], None] = time.sleep,
        rng: Callable[[], float] = random.random,
    ) -> None:
        super().__init__(
            base_url=base_url,
            token=token,
            admin_token=admin_token,
            timeout=timeout,
            retries=retries,
            backoff=backoff,
            max_backoff=max_backoff,
            rng=rng,
            injected=http_client is not None,
        )
        self._owns_http = http_client is None
        self._http = http_client or httpx.Client(timeout=DEFAULT_TIMEOUT_S)
        self._sleep = sleep

    def __enter__(self) -> LognnClient:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def close(self) -> None:
        if self._owns_http:
            self._http.close()

    def _send(self, call: _Call[T]) -> T:
        attempt = 0
        while True:
            try:
                response = self._http.request(call.method, self._policy.url(call.path), **self._request_arguments(call))
                return self._policy.result(call, response)
            except httpx.TransportError as failure:
                delay = self._policy.retry_delay(call, attempt, failure)
                if delay is None:
                    raise transport_error(call, failure) from failure
            except Unavailable as failure:
                delay = self._policy.retry_delay(call, attempt, failure)
                if delay is None:
                    raise
            self._sleep(delay)
            attempt += 1

    def allocate(
        self,
        request: CellRequest,
        *,
        solver: str | None = None,
        model_version: str | None = None,
        time_budget_ms: float | None = None,
        warm_start: WarmStartHints | None = None,
    ) -> AllocateResponse:
        """``POST /allocate``. Each keyword, when given, overrides the request's own field:
        ``solver``; ``model_version`` pins the version that answers (:class:`NotFound` when the
        store has none of that name); ``time_budget_ms`` caps iterative solvers; ``warm_start``
        is the previous slot's association (e.g. ``previous_answer.association()``)."""
        options = CellOptions(solver, model_version, time_budget_ms, warm_start)
        return self._send(_allocate(request, options))

    def allocate_batch(
        self,
        cells: BatchRequest | list[CellRequest],
        *,
        solver: str | None = None,
        model_version: str | None = None,
        time_budget_ms: float | None = None,
    ) -> BatchResponse:
        """``POST /allocate/batch``: one answer per cell, in order; a cell the service refuses is an
        :class:`~clients.models.ErrorItem` in ``results`` (never an exception). The keywords
        override every cell's own field."""
        return self._send(_allocate_batch(cells, CellOptions(solver, model_version, time_budget_ms)))

    def finetune(self, request: FinetuneRequest | Mapping[str, Any] | None = None) -> FinetuneAccepted:
        """``POST /finetune``: start a background job (202)."""
        return self._send(_finetune(request))

    def get_job(self, job_id: str) -> Job:
        return self._send(_get_job(job_id))

    def cancel_job(self, job_id: str) -> Job:
        return self._send(_cancel_job(job_id))

    def wait_for_job(
        self,
        job_id: str,
        *,
        poll_interval: float = 0.5,
        timeout: float = 600.0,
        progress: ProgressCallback | None = None,
    ) -> Job:
        """Poll until the job finishes; ``progress(job)`` sees each state once, when a poll
        finds the job changed (so a printing callback does not repeat ``running 0/20``).

        Raises :class:`WaitTimeout` (carrying the last state) after ``timeout`` seconds.
        """
        deadline = time.monotonic() + timeout
        reported: Job | None = None
        while True:
            job = self.get_job(job_id)
            if progress is not None and job != reported:
                progress(job)
                reported = job
            if job.finished:
                return job
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise WaitTimeout(f"job {job_id} still {job.status} after {timeout:g} s", job)
            self._sleep(min(poll_interval, remaining))

    def models(self) -> ModelList:
        return self._send(_models())

    def active_model(self) -> ModelVersion:
        return self._send(_active_model())

    def activate(self, version: str) -> ModelVersion:
        return self._send(_activate(version))

    def health(self) -> Health:
        """``GET /healthz`` (liveness)."""
        return self._send(_health_call("/healthz"))

    def ready(self) -> Health:
        """``GET /readyz``: ``ok`` is False while the model is still loading (503)."""
        return self._send(_health_call("/readyz"))

    def metrics(self) -> str:
        """``GET /metrics`` as Prometheus text."""
        return self._send(_metrics())


class AsyncLognnClient(_Base):
    """The asyncio twin of :class:`LognnClient`, over an ``httpx.AsyncClient``; ``sleep`` is a
    coroutine function.

    ``wait_for_job``'s ``progress`` may be a plain function or a coroutine function.
    """

    def __init__(
        self,
        *,
        base_url: str | None = None,
        token: str | None = None,
        admin_token: str | None = None,
        timeout: TimeoutOption | None = None,
        retries: int = 3,
        backoff: float = 0.5,
        max_backoff: float = 10.0,
        http_client: httpx.AsyncClient | None = None,
        sleep: Callable[[float], Awaitable[None]] | None = None,
        rng: Callable[[], float] = random.random,
    ) -> None:
        super().__init__(
            base_url=base_url,
            token=token,
            admin_token=admin_token,
            timeout=timeout,
            retries=retries,
            backoff=backoff,
            max_backoff=max_backoff,
            rng=rng,
            injected=http_client is not None,
        )
        self._owns_http = http_client is None
        self._http = http_client or httpx.AsyncClient(timeout=DEFAULT_TIMEOUT_S)
        if sleep is None:  # asyncio is imported here, so the sync client's users do without it
            import asyncio

            sleep = asyncio.sleep
        self._sleep = sleep

    async def __aenter__(self) -> AsyncLognnClient:
        return self

    async def __aexit__(self, *exc_info: object) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        if self._owns_http:
            await self._http.aclose()

    async def _send(self, call: _Call[T]) -> T:
        attempt = 0
        while True:
            try:
                arguments = self._request_arguments(call)
                response = await self._http.request(call.method, self._policy.url(call.path), **arguments)
                return self._policy.result(call, response)
            except httpx.TransportError as failure:
                delay = self._policy.retry_delay(call, attempt, failure)
                if delay is None:
                    raise transport_error(call, failure) from failure
            except Unavailable as failure:
                delay = self._policy.retry_delay(call, attempt, failure)
                if delay is None:
                    raise
            await self._sleep(delay)
            attempt += 1

    async def allocate(
        self,
        request: CellRequest,
        *,
        solver: str | None = None,
        model_version: str | None = None,
        time_budget_ms: float | None = None,
        warm_start: WarmStartHints | None = None,
    ) -> AllocateResponse:
        options = CellOptions(solver, model_version, time_budget_ms, warm_start)
        return await self._send(_allocate(request, options))

    async def allocate_batch(
        self,
        cells: BatchRequest | list[CellRequest],
        *,
        solver: str | None = None,
        model_version: str | None = None,
        time_budget_ms: float | None = None,
    ) -> BatchResponse:
        return await self._send(_allocate_batch(cells, CellOptions(solver, model_version, time_budget_ms)))

    async def finetune(self, request: FinetuneRequest | Mapping[str, Any] | None = None) -> FinetuneAccepted:
        return await self._send(_finetune(request))

    async def get_job(self, job_id: str) -> Job:
        return await self._send(_get_job(job_id))

    async def cancel_job(self, job_id: str) -> Job:
        return await self._send(_cancel_job(job_id))

    async def wait_for_job(
        self,
        job_id: str,
        *,
        poll_interval: float = 0.5,
        timeout: float = 600.0,
        progress: Callable[[Job], Any | Awaitable[Any]] | None = None,
    ) -> Job:
        deadline = time.monotonic() + timeout
        reported: Job | None = None
        while True:
            job = await self.get_job(job_id)
            if progress is not None and job != reported:
                outcome = progress(job)
                if inspect.isawaitable(outcome):
                    await outcome
                reported = job
            if job.finished:
                return job
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise WaitTimeout(f"job {job_id} still {job.status} after {timeout:g} s", job)
            await self._sleep(min(poll_interval, remaining))

    async def models(self) -> ModelList:
        return await self._send(_models())

    async def active_model(self) -> ModelVersion:
        return await self._send(_active_model())

    async def activate(self, version: str) -> ModelVersion:
        return await self._send(_activate(version))

    async def health(self) -> Health:
        return await self._send(_health_call("/healthz"))

    async def ready(self) -> Health:
        return await self._send(_health_call("/readyz"))

    async def metrics(self) -> str:
        return await self._send(_metrics())
