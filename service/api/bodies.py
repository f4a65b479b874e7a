"""Request bodies read by the routes themselves, and the error answers their OpenAPI declares.

Bodies are read by :func:`read_raw_body` and :func:`parse_body` rather than by FastAPI, so the
content type, the byte limit and strict JSON (no NaN or Infinity literals) are enforced before
any parsing, and every failure gets the error body of docs/API.md. The users, servers and links
of a large body are counted from its bytes (:func:`count_entries`) before it is parsed: a
15 MB body of 400k small objects would otherwise be refused only after pydantic had built
them all, at 1-4 s and hundreds of MB (docs/RELIABILITY.md, "Nothing left behind").
An /allocate body, and a batch of them, is decoded by msgspec into structs generated from
the pydantic models (:func:`parse_cell`, :func:`decode_batch`, :mod:`.fast_schemas`), and by
pydantic only when msgspec refuses it.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, TypeVar, cast

import msgspec
import numpy as np
from fastapi import Request
from pydantic import BaseModel, ValidationError

from service.infra.settings import Settings

from .errors import invalid, validation_problems
from .fast_schemas import FastCell, struct_of
from .scenarios import Cell, bad_request
from .schemas import AllocateRequest, BatchRequest, ErrorResponse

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


_decode_cell = msgspec.json.Decoder(FastCell).decode


def parse_cell(raw: bytes) -> Cell:
    """An /allocate body as a :class:`FastCell` (1.6x faster than pydantic for a dense body,
    3.5x for a sparse one); a body msgspec refuses, for any reason, is parsed by pydantic,
    whose 422 it gets."""
    try:
        return cast(Cell, _decode_cell(raw))  # FastCell has AllocateRequest's fields (fast_schemas)
    except Exception:  # not only DecodeError: bytes that are not UTF-8 raise UnicodeDecodeError
        return parse_body(raw, AllocateRequest)


# Typed Any: the struct's fields are BatchRequest's, which mypy cannot see in a generated type.
_decode_batch: Callable[[bytes], Any] = msgspec.json.Decoder(struct_of(BatchRequest)).decode


def decode_batch(raw: bytes) -> list[Cell] | None:
    """A batch's cells as :class:`FastCell` when msgspec accepts every one of them, else None:
    the batch is then read cell by cell by pydantic, each bad cell its own error."""
    try:
        return _decode_batch(raw).cells
    except Exception:  # whatever msgspec refuses, as in parse_cell
        return None


@dataclass(frozen=True)
class EntryCounts:
    """The users, servers and links of every cell of a body together; ``links`` counts the
    sparse links and the dense ``channel_gains`` entries, ``dense`` says whether any cell is dense."""

    users: int
    servers: int
    links: int
    dense: bool


_ARRAY_KEYS = ("users", "servers", "links", "channel_gains")
# What follows a key whose value is an array.
_ARRAY_VALUE = re.compile(rb"\s*:\s*\[")


# What count_entries_if_large(scan=False) answers for a body that could be over the limits.
_MAYBE = EntryCounts(-1, -1, -1, False)


def count_entries_if_large(raw: bytes, settings: Settings, scan: bool = True) -> EntryCounts | None:
    """:func:`count_entries` of a body that could be over the limits, None for one that cannot
    (fewer objects and commas in all than any limit: the usual body costs two byte counts).
    With ``scan`` False, a body that could be over them is not counted: the answer is only
    whether it is None."""
    objects, commas = raw.count(b"{"), raw.count(b",")
    # Dense entries number at most the commas plus one per matrix (at most one per object).
    if objects <= min(settings.max_users, settings.max_servers) and 2 * objects + commas <= settings.max_links:
        return None
    return count_entries(raw) if scan else _MAYBE


# Values a legal cell may hold per user, server and link (an object, its fields' separators
# and its own), and a margin for the envelope and params (docs/RELIABILITY.md, "Nothing left behind").
_VALUES_PER_USER, _VALUES_PER_SERVER, _VALUES_PER_LINK, _VALUES_MARGIN = 4, 3, 4, 64


def parse_first(raw: bytes, settings: Settings) -> bool:
    """Whether a body may be parsed before its entries are counted: it holds no more objects,
    and no more values (objects plus commas), than the largest cell within the limits (two
    byte counts), so parsing it, or listing the problems of each of its objects, costs no more
    than for a cell of a size the service accepts. Its counts then come from the parse
    (:func:`parsed_counts`), and its bytes are counted only if it fails to parse; a larger
    body is counted first (:func:`count_entries`), as before."""
    limits = settings.max_users + settings.max_servers + settings.max_links
    values = (
        _VALUES_PER_USER * settings.max_users
        + _VALUES_PER_SERVER * settings.max_servers
        + _VALUES_PER_LINK * settings.max_links
    )
    objects = raw.count(b"{")
    return objects <= limits + _VALUES_MARGIN and objects + raw.count(b",") <= values + _VALUES_MARGIN


def parsed_counts(
    users: int, servers: int, links: Sequence[Any] | None, channel_gains: Sequence[Sequence[Any]] | None
) -> EntryCounts:
    """What :func:`count_entries` gives for the bytes of a body that parsed into these fields:
    a matrix's entries are its commas plus one, so an empty row counts as one."""
    dense = sum(max(len(row), 1) for row in channel_gains) if channel_gains else 0
    return EntryCounts(users, servers, len(links or ()) + dense, dense > 0)


def count_entries(raw: bytes) -> EntryCounts:
    """The users, servers and links of a JSON body, from its bytes alone: exact for a body
    that parses (the parse still checks everything else); for one that does not, which is
    refused either way, they may be off. A few vectorised passes over the bytes, with no
    object built per entry.

    Escaped backslashes and quotes are blanked first, so every quote left opens or closes a
    string: a byte is outside every string when an even number of quotes precede it, and
    brackets outside strings give each array's extent and its elements."""
    text = raw.replace(b"\\\\", b"__").replace(b'\\"', b"__") if b"\\" in raw else raw
    starts = sorted((end, name) for name in _ARRAY_KEYS for end in _array_keys(text, name))
    counts = dict.fromkeys(_ARRAY_KEYS, 0)
    if starts:
        structure = _Structure(text)
        limits = [start for start, _ in starts[1:]] + [len(text)]
        for (start, name), limit in zip(starts, limits, strict=True):
            end, elements = structure.array(start, limit)
            if name == "channel_gains":  # rows of numbers: the entries are the commas plus one
                counts[name] += structure.commas_between(start, end) + 1 if len(elements) else 0
            else:
                counts[name] += int(np.count_nonzero(structure.data[elements] == ord("{")))
    return EntryCounts(
        counts["users"], counts["servers"], counts["links"] + counts["channel_gains"], counts["channel_gains"] > 0
    )


def _array_keys(text: bytes, name: str) -> list[int]:
    """Where the arrays of key ``name`` begin (just after their ``[``). In the escape-free
    text a quoted name is a whole string, so in valid JSON this finds keys, never text."""
    quoted, found, at = f'"{name}"'.encode(), [], text.find(f'"{name}"'.encode())
    while at >= 0:
        value = _ARRAY_VALUE.match(text, at + len(quoted))
        if value is not None:
            found.append(value.end())
        at = text.find(quoted, at + len(quoted))
    return found


class _Structure:
    """The positions of a text's brackets, braces and commas outside strings."""

    def __init__(self, text: bytes) -> None:
        self.data = np.frombuffer(text, dtype=np.uint8)
        self._quotes = np.flatnonzero(self.data == ord('"'))
        self.opens = self._outside((self.data == ord("{")) | (self.data == ord("[")))
        self.closes = self._outside((self.data == ord("}")) | (self.data == ord("]")))
        self._commas: np.ndarray | None = None  # only dense cells need them

    def _outside(self, mask: np.ndarray) -> np.ndarray:
        positions = np.flatnonzero(mask)
        return positions[np.searchsorted(self._quotes, positions) % 2 == 0]

    def commas_between(self, start: int, end: int) -> int:
        if self._commas is None:
            self._commas = self._outside(self.data == ord(","))
        return int(np.searchsorted(self._commas, end) - np.searchsorted(self._commas, start))

    def array(self, start: int, limit: int) -> tuple[int, np.ndarray]:
        """The end of the array whose first element may begin at ``start`` (at most
        ``limit``) and the positions of its elements that are arrays or objects."""
        opens = self.opens[np.searchsorted(self.opens, start) : np.searchsorted(self.opens, limit)]
        closes = self.closes[np.searchsorted(self.closes, start) : np.searchsorted(self.closes, limit)]
        # The nesting depth after each closing bracket, 0 being the array's own level.
        depth_after_close = np.searchsorted(opens, closes) - np.arange(1, len(closes) + 1)
        closed = np.flatnonzero(depth_after_close < 0)
        end = int(closes[closed[0]]) if len(closed) else limit
        opens = opens[opens < end]
        depth_before_open = np.arange(len(opens)) - np.searchsorted(closes, opens)
        return end, opens[depth_before_open == 0]
