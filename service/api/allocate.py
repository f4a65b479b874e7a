"""The allocate routes (docs/API.md). Each one checks, delegates to :class:`service.serving.runtime.Service`, answers.

Request bodies are read by :func:`read_raw_body`, :func:`parse_cell` and :func:`parse_body` (:mod:`.bodies`).
"""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

import orjson
from fastapi import APIRouter, Depends, Request, Response
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from service.core.problem import NumericalRangeError
from service.infra.settings import Settings
from service.serving.admission import Admission, Overloaded
from service.serving.isolation import SolverCrashed
from service.serving.models import UnknownModelVersion
from service.serving.runtime import Service
from service.serving.solve import Solution, UnanswerableCell

from .answers import response_body
from .bodies import (
    EntryCounts,
    count_entries,
    count_entries_if_large,
    decode_batch,
    errors,
    parse_body,
    parse_cell,
    parse_first,
    parsed_counts,
    read_raw_body,
)
from .deps import ServiceDep, require_api_token
from .errors import ApiError, error_body, invalid, validation_problems
from .scenarios import Cell, ParsedScenario, check_solver, limit_problems, read_scenario
from .schemas import AllocateRequest, AllocateResponse, BatchResponse, ErrorResponse

router = APIRouter()

ERRORS = errors(401, 403, 404, 413, 415, 422, 429)
# Bodies up to this size are parsed on the event loop itself: a 90 x 30 dense cell (60 KB)
# parses and checks in about 1 ms, less than the two thread hops a solver thread costs
# (0.35 ms at 90 x 30, and the GIL they hand back and forth); larger ones stay off the loop.
INLINE_PREPARE_BYTES = 128 * 1024


# -- /allocate -----------------------------------------------------------------------------


@router.post(
    "/allocate",
    response_model=AllocateResponse,
    tags=["allocate"],
    responses={
        **ERRORS,
        200: {"description": "a feasible allocation and its predicted delay"},
        503: {
            "model": ErrorResponse,
            "description": "the solver process died while solving this cell (it is replaced); see Retry-After",
        },
    },
    openapi_extra={
        "requestBody": {
            "required": True,
            "content": {"application/json": {"schema": {"$ref": "#/components/schemas/AllocateRequest"}}},
        }
    },
    dependencies=[Depends(require_api_token)],
)
async def allocate(request: Request, service: ServiceDep) -> Response:
    """Allocate offload, power and CPU for one cell with the chosen solver."""
    async with admitted(service.admission):
        raw = await read_raw_body(request, service.settings)
        if len(raw) <= INLINE_PREPARE_BYTES:
            parsed = _prepare(service, raw)
        else:
            parsed = await service.run(_prepare, service, raw)
        queued = service.solvers[parsed.request.solver].iterative
        if not queued:
            result = await _solve_quick(service, parsed)
    # An iterative solver waits in its own queue, holding none of the /allocate slots.
    if queued:
        result = await _solve_alone(service, parsed)
    answer = _answer(service, parsed, result)
    service.remember(parsed.scenario)
    request.state.solver = answer["solver"]
    request.state.pipeline = answer["pipeline"]
    return json_response(answer, answer["model_version"])


@asynccontextmanager
async def admitted(admission: Admission) -> AsyncIterator[None]:
    """Hold an admission slot; a refusal is a 429 with an honest Retry-After (docs/API.md)."""
    try:
        slot = admission.slot()
        await slot.__aenter__()
    except Overloaded as error:
        raise ApiError(429, str(error), headers={"Retry-After": str(error.retry_after_s)}) from None
    try:
        yield
    finally:
        await slot.__aexit__(None, None, None)


def json_response(body: dict, model_version: str | None) -> Response:
    """``body`` serialised by orjson (several times faster than json, with the same
    round-tripping float text), with the answering model's X-Model-Version."""
    return Response(
        orjson.dumps(body), media_type="application/json", headers={"X-Model-Version": model_version or "none"}
    )


def _prepare(service: Service, raw: bytes) -> ParsedScenario:
    """Parse and check one body on a solver thread (large bodies stay off the loop). One over
    the size limits is refused with its entries' counts. A body no larger than the largest
    legal cell is parsed first and counted from the parse (its bytes only when it does not
    parse, so that a 413 still comes before the 422 of a body that is both), so a large legal
    body is read once rather than scanned and then parsed; a larger one is counted from its
    bytes before it is parsed (:mod:`.bodies`)."""
    settings = service.settings
    if count_entries_if_large(raw, settings, scan=False) is None:  # too small to be over a limit
        return prepare_cell(service, parse_cell(raw))
    if not parse_first(raw, settings):
        _refuse_over_limits(count_entries(raw), settings)
        return prepare_cell(service, parse_cell(raw))
    try:
        body = parse_cell(raw)
    except ApiError:
        _refuse_over_limits(count_entries(raw), settings)
        raise
    _refuse_over_limits(parsed_counts(len(body.users), len(body.servers), body.links, body.channel_gains), settings)
    return prepare_cell(service, body)


def _refuse_over_limits(counts: EntryCounts, settings: Settings) -> None:
    problems = limit_problems(counts.users, counts.servers, counts.links, counts.dense, settings)
    if problems:
        raise invalid(problems, status=413)


def prepare_cell(service: Service, body: Cell, prefix: str = "") -> ParsedScenario:
    """The cell's solve request and ids, after every check that needs no solver."""
    check_solver(body.solver, list(service.solvers), field=f"{prefix}solver")
    parsed = read_scenario(body, service.settings, prefix)
    if parsed.scenario.num_users == 0:
        message = (
            f"every user of the cell is unserved (no usable link and no local_cpu): {', '.join(parsed.unserved[:5])}"
        )
        raise invalid([(f"{prefix}users", message)])
    return parsed


# What refuses one cell: its error answer, in a batch that cell's alone (:func:`_cell_error`).
CELL_ERRORS = (UnknownModelVersion, NumericalRangeError, UnanswerableCell, SolverCrashed, Overloaded)


async def _solve_quick(service: Service, parsed: ParsedScenario) -> Solution | Exception:
    """A quick solver's result: lognn's through the micro-batcher, another's on a solver thread."""
    if parsed.request.solver == "lognn":
        [result] = await service.solving.solve_lognn_batched([parsed.request])
        return result
    return await _solve_alone(service, parsed)


async def _solve_alone(service: Service, parsed: ParsedScenario) -> Solution | Exception:
    """The cell's solution by a solver other than lognn, or the :data:`CELL_ERRORS` that refused it."""
    request = parsed.request
    try:
        if service.solvers[request.solver].iterative:
            return await service.solving.solve_iterative(request)
        return await service.run(service.solving.solve, request)
    except CELL_ERRORS as error:
        return error


def _answer(service: Service, parsed: ParsedScenario, result: Solution | Exception) -> dict:
    """The cell's answer body, its solution offered to the quality sampler first; raises the
    cell's error answer for an exception (:func:`_cell_error`)."""
    if isinstance(result, Exception):
        raise _cell_error(result, parsed)
    service.quality.offer(parsed.scenario, result)
    return response_body(parsed, result)


def _cell_error(error: Exception, parsed: ParsedScenario) -> Exception:
    """A solver's exception as the cell's error answer (an ApiError); anything else as it is."""
    if isinstance(error, (UnknownModelVersion, NumericalRangeError, UnanswerableCell)):
        return solve_error(error, parsed)
    if isinstance(error, Overloaded):
        return ApiError(429, str(error), headers={"Retry-After": str(error.retry_after_s)})
    if isinstance(error, SolverCrashed):
        return ApiError(503, str(error), headers={"Retry-After": "1"})
    return error


def solve_error(error: Exception, parsed: ParsedScenario) -> ApiError:
    """The error answer of a cell that could not be solved, its fields named with the cell's prefix."""
    if isinstance(error, UnknownModelVersion):
        return ApiError(
            404,
            str(error),
            code="model_version_not_found",
            details=[{"field": f"{parsed.prefix}model_version", "message": str(error)}],
        )
    if isinstance(error, NumericalRangeError):
        return invalid(
            [(parsed.field_of(error), f"the cell is numerically out of range: {error.message}")],
            code="numerically_out_of_range",
        )
    return invalid([(None, str(error))], code="unanswerable")


@router.post(
    "/allocate/batch",
    response_model=BatchResponse,
    tags=["allocate"],
    responses={**errors(401, 403, 413, 415, 422, 429), 200: {"description": "one answer or error per cell, in order"}},
    openapi_extra={
        "requestBody": {
            "required": True,
            "content": {"application/json": {"schema": {"$ref": "#/components/schemas/BatchRequest"}}},
        }
    },
    dependencies=[Depends(require_api_token)],
)
async def allocate_batch(request: Request, service: ServiceDep) -> Response:
    """Allocate several cells at once; lognn cells share batched forward passes (with each other
    and with concurrent /allocate calls)."""
    async with admitted(service.admission):
        raw = await read_raw_body(request, service.settings)
        cells, results = await service.run(_prepare_batch, service, raw)
        solvers = {index: service.solvers[parsed.request.solver] for index, parsed in cells.items()}
        lognn = [index for index, spec in solvers.items() if spec.name == "lognn"]
        solved = await service.solving.solve_lognn_batched([cells[index].request for index in lognn])
        outcomes: dict[int, Solution | Exception] = dict(zip(lognn, solved, strict=True))
        for index, spec in solvers.items():
            if spec.name != "lognn" and not spec.iterative:
                outcomes[index] = await _solve_alone(service, cells[index])
    iterative = [index for index, spec in solvers.items() if spec.iterative]
    answered = await asyncio.gather(*(_solve_alone(service, cells[index]) for index in iterative))
    outcomes.update(zip(iterative, answered, strict=True))
    for index, parsed in cells.items():
        results[index] = _item_body(service, parsed, outcomes[index])
        if "error" not in results[index]:
            service.remember(parsed.scenario)
    # The latency series names a solver only when every answered cell had the same one.
    answered_by = {result["solver"] for result in results if "error" not in result}
    request.state.solver = answered_by.pop() if len(answered_by) == 1 else ""
    return json_response({"results": results}, service.model_version)


def _item_body(service: Service, parsed: ParsedScenario, result: Solution | Exception) -> dict:
    """A batch item's answer, or the error body of that cell alone."""
    try:
        return _answer(service, parsed, result)
    except ApiError as error:
        return error_body(error)


def _prepare_batch(service: Service, raw: bytes) -> tuple[dict[int, ParsedScenario], list]:
    """Every cell parsed and checked: (the good cells by index, the results list with each bad
    cell's error body in place). A batch msgspec reads whole is read once; otherwise the
    envelope is parsed first and each cell on its own, so one malformed cell is that cell's
    error. A batch over the size limits is refused from a byte count before it is parsed."""
    counts = count_entries_if_large(raw, service.settings)
    if counts is not None:
        problems = batch_limit_problems(counts.users, counts.servers, counts.links, service.settings)
        if problems:
            raise invalid(problems, status=413)
    decoded = decode_batch(raw)
    raw_cells = parse_body(raw, RawBatch).cells if decoded is None else list(map(_counted_fields, decoded))
    check_batch_limits(raw_cells, service.settings)
    results: list = [None] * len(raw_cells)
    cells: dict[int, ParsedScenario] = {}
    for index, raw_cell in enumerate(raw_cells):
        prefix = f"cells[{index}]."
        try:
            body = read_cell(raw_cell, prefix) if decoded is None else decoded[index]
            cells[index] = prepare_cell(service, body, prefix)
        except ApiError as error:
            results[index] = error_body(error)
    return cells, results


class RawBatch(BaseModel):
    """A batch's envelope; its cells are validated one by one (:func:`read_cell`)."""

    model_config = ConfigDict(extra="forbid", strict=True)

    cells: list[Any] = Field(min_length=1)


def read_cell(raw: Any, prefix: str) -> AllocateRequest:
    """One batch cell as an :class:`AllocateRequest`, or a 422 naming ``cells[k].<field>``."""
    try:
        return AllocateRequest.model_validate(raw)
    except ValidationError as error:
        raise invalid(validation_problems(error.errors(), prefix)) from None


def _counted_fields(cell: Cell) -> dict[str, Any]:
    """The fields of a decoded cell that :func:`check_batch_limits` counts, as in a raw cell."""
    return {"users": cell.users, "servers": cell.servers, "channel_gains": cell.channel_gains, "links": cell.links}


def _count(value: Any) -> int:
    return len(value) if isinstance(value, list) else 0


def check_batch_limits(raw_cells: list[Any], settings: Settings) -> None:
    """413 when the batch as a whole is over the users, servers or links limits (counted on the
    raw cells, before any of them is validated, or on the fields of decoded ones)."""
    cells = [cell for cell in raw_cells if isinstance(cell, dict)]
    users = sum(_count(cell.get("users")) for cell in cells)
    servers = sum(_count(cell.get("servers")) for cell in cells)
    links = sum(
        _count(cell.get("users")) * _count(cell.get("servers"))
        if cell.get("channel_gains") is not None
        else _count(cell.get("links"))
        for cell in cells
    )
    problems = batch_limit_problems(users, servers, links, settings)
    if problems:
        raise invalid(problems, status=413)


def batch_limit_problems(users: int, servers: int, links: int, settings: Settings) -> list[tuple[str | None, str]]:
    """What is over the users, servers and links limits in a whole batch."""
    return [
        ("cells", f"the batch has {count} {name} in all, the limit is {limit}")
        for name, count, limit in (
            ("users", users, settings.max_users),
            ("servers", servers, settings.max_servers),
            ("links", links, settings.max_links),
        )
        if count > limit
    ]
