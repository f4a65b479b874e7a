"""From a validated cell to a :class:`SolveRequest`, with the checks pydantic cannot do.

The cell is an :class:`AllocateRequest` or the struct msgspec decoded from the same body
(:mod:`.fast_schemas`): both have the same fields, read here by attribute (:class:`Cell`),
except a link, a dict in the model (``LinkIn`` is a TypedDict) and a struct in the fast form.
Its parser has already checked types, signs and finiteness. Here come the size limits (413),
the cross-field rules (one link form, unique ids, matrix shape, known link ends) and the
mapping between ids and tensor indices. Users with no positive-gain link and no local CPU
are unserved: they are left out of the scenario and listed in the answer (docs/API.md).
The links are sorted once, by (user, server), and the scenario checked once, here: the
tensors are built so that :meth:`Scenario.check`'s invariants hold by construction (sorted
unique links, known ends, positive gains, every user linked or with a local CPU), which
tests/service/api/test_scenarios.py checks, so the request path does not run it again.
The body is read once: each column (ids, sizes, CPUs, link ends and gains) is taken from the
parsed objects in one C-level pass (``map`` of an attribute or item getter into
``np.fromiter``), with no Python loop body per user or link.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from itertools import chain, repeat
from operator import attrgetter, itemgetter
from typing import Any, Protocol

import numpy as np
import torch

from service.api.errors import ApiError, invalid
from service.api.schemas import ErrorCode, ParamsIn
from service.core.problem import NumericalRangeError, Params, Scenario
from service.core.problem.types import stable_order
from service.core.wording import counted
from service.infra.settings import Settings
from service.solvers import SolveRequest

# A warm start's "no hint" for a user, and its "computes locally" (solvers.base.SolveRequest).
NO_HINT = -2
LOCAL_HINT = -1


class UserFields(Protocol):
    @property
    def id(self) -> str: ...
    @property
    def task_size(self) -> float: ...
    @property
    def local_cpu(self) -> float | None: ...


class ServerFields(Protocol):
    @property
    def id(self) -> str: ...
    @property
    def cpu(self) -> float: ...


class WarmStartFields(Protocol):
    @property
    def user(self) -> str: ...
    @property
    def server(self) -> str | None: ...


class Cell(Protocol):
    """What the builder reads of a cell: an AllocateRequest's fields, in either parsed form."""

    @property
    def users(self) -> Sequence[UserFields]: ...
    @property
    def servers(self) -> Sequence[ServerFields]: ...
    @property
    def channel_gains(self) -> Sequence[Sequence[float]] | None: ...
    @property
    def links(self) -> Sequence[Any] | None: ...
    @property
    def params(self) -> Any: ...
    @property
    def solver(self) -> str: ...
    @property
    def model_version(self) -> str | None: ...
    @property
    def time_budget_ms(self) -> float | None: ...
    @property
    def warm_start(self) -> Sequence[WarmStartFields] | None: ...


@dataclass(frozen=True)
class ParsedScenario:
    """One cell's solve request (what the solvers get) and how its indices map back to the body.

    ``user_ids`` and ``user_positions`` are the served users (in scenario order) and their
    positions in ``users``; ``link_origin`` [E] is each scenario link's place in the body: the
    flat index i M + j of ``channel_gains[i][j]`` when ``dense_columns`` is M, else its index
    in ``links`` (field names are only formed for an error, not per request).
    """

    request: SolveRequest
    user_ids: list[str]
    server_ids: list[str]
    unserved: list[str]
    user_positions: list[int]
    link_origin: torch.Tensor
    dense_columns: int | None
    prefix: str = ""

    @property
    def scenario(self) -> Scenario:
        return self.request.scenario

    def link_field(self, index: int) -> str:
        """The request field of scenario link ``index``."""
        origin = int(self.link_origin[index])
        if self.dense_columns is not None:
            row, column = divmod(origin, self.dense_columns)
            return f"{self.prefix}channel_gains[{row}][{column}]"
        return f"{self.prefix}links[{origin}].gain"

    def field_of(self, error: NumericalRangeError) -> str | None:
        """The request field that a numerical-range error of the scenario points at."""
        index = error.index
        if error.entity == "params":
            return f"{self.prefix}params.{error.quantity}"
        if index is None:
            return None
        if error.entity == "user":
            user = f"{self.prefix}users[{self.user_positions[index]}]"
            # "gain" or "cpu" at a user: none of its options is usable, which is the user's whole row.
            return f"{user}.{error.quantity}" if error.quantity in ("task_size", "local_cpu") else user
        if error.entity == "server":
            # "gain" at a server: the gains of its column together overflow, not one field.
            server = f"{self.prefix}servers[{index}]"
            return f"{server}.cpu" if error.quantity == "cpu" else server
        return self.link_field(index) if index < self.link_origin.shape[0] else None


def read_scenario(body: Cell, settings: Settings, prefix: str = "") -> ParsedScenario:
    """Check ``body`` against the limits and the contract's rules; raises :class:`ApiError` (413 or 422)."""
    check_limits(body, settings, prefix)
    user_ids = list(map(_ID, body.users))
    server_ids = list(map(_ID, body.servers))
    problems = _link_form_problems(body, prefix)
    problems += _duplicate_ids(user_ids, f"{prefix}users") + _duplicate_ids(server_ids, f"{prefix}servers")
    if problems:
        raise invalid(problems)
    if body.channel_gains is not None:
        problems = _dense_shape_problems(body.channel_gains, len(user_ids), len(server_ids), prefix)
        if problems:
            raise invalid(problems)
        users, servers, gains, origin = _dense_links(body.channel_gains, len(server_ids))
        columns: int | None = len(server_ids)
    else:
        users, servers, gains, origin = _sparse_links(body.links or [], user_ids, server_ids, prefix)
        columns = None
    return _served_scenario(body, user_ids, server_ids, users, servers, gains, origin, columns, prefix)


_ID = attrgetter("id")
_LOCAL_CPU = attrgetter("local_cpu")


def _floats(values: Iterable, count: int) -> torch.Tensor:
    """A float64 tensor of ``count`` numbers from an iterable, in one C-level pass."""
    return torch.from_numpy(np.fromiter(values, dtype=np.float64, count=count))


def check_limits(body: Cell, settings: Settings, prefix: str = "") -> None:
    """413 when a cell is over the configured users, servers or links."""
    dense = body.channel_gains is not None
    link_entries = len(body.users) * len(body.servers) if dense else len(body.links or ())
    problems = limit_problems(len(body.users), len(body.servers), link_entries, dense, settings, prefix)
    if problems:
        raise invalid(problems, status=413)


def limit_problems(
    users: int, servers: int, links: int, dense: bool, settings: Settings, prefix: str = ""
) -> list[tuple[str | None, str]]:
    """What is over the users, servers and links limits in one cell (links: the dense
    ``channel_gains`` entries when ``dense``, else the sparse ``links``)."""
    limits = [
        ("users", users, settings.max_users),
        ("servers", servers, settings.max_servers),
        ("channel_gains" if dense else "links", links, settings.max_links),
    ]
    return [
        (f"{prefix}{name}", f"{prefix}{name} has {count} entries, the limit is {limit}")
        for name, count, limit in limits
        if count > limit
    ]


def _served_scenario(
    body: Cell,
    user_ids: list[str],
    server_ids: list[str],
    users: torch.Tensor,
    servers: torch.Tensor,
    gains: torch.Tensor,
    origin: torch.Tensor,
    columns: int | None,
    prefix: str,
) -> ParsedScenario:
    """The solve request of the served users (linked users and users with a local CPU), from
    the links in (user, server) order."""
    count = len(user_ids)
    local_cpus = list(map(_LOCAL_CPU, body.users))
    if any(local_cpus):
        local = _floats((value or 0.0 for value in local_cpus), count)
    else:  # the usual cell: no user computes locally
        local = torch.zeros(count, dtype=torch.float64)
    linked = torch.zeros(count, dtype=torch.bool)
    linked[users] = True
    served = linked | (local > 0)
    everyone = bool(served.all())
    positions = torch.arange(len(body.users)) if everyone else torch.nonzero(served).flatten()
    task = _floats(map(attrgetter("task_size"), body.users), count)
    cpu = _floats(map(attrgetter("cpu"), body.servers), len(server_ids))
    params = Params(**{name: getattr(body.params, name) for name in ParamsIn.model_fields}) if body.params else Params()
    if everyone:
        link_user = users
    else:
        # Renumbering the served users keeps their order, so the links stay in (user, server) order.
        renumber = torch.full((len(body.users),), -1, dtype=torch.int64)
        renumber[positions] = torch.arange(positions.shape[0])
        task, local, link_user = task[positions], local[positions], renumber[users]
    scenario = Scenario(task, cpu, link_user, servers, gains, local, params)
    unserved: list[str] = []
    if not everyone:
        unserved = [user_ids[i] for i in torch.nonzero(~served).flatten().tolist()]
        user_ids = [user_ids[i] for i in positions.tolist()]
    budget = None if body.time_budget_ms is None else body.time_budget_ms / 1000.0
    warm_start = _warm_start(body, user_ids, server_ids) if body.warm_start else None
    request = SolveRequest(scenario, body.solver, body.model_version, budget, warm_start)
    return ParsedScenario(request, user_ids, server_ids, unserved, positions.tolist(), origin, columns, prefix)


def _warm_start(body: Cell, user_ids: list[str], server_ids: list[str]) -> torch.Tensor:
    """The warm start as server indices of the served users; unknown ids are ignored."""
    user_index = {uid: i for i, uid in enumerate(user_ids)}
    server_index = {sid: j for j, sid in enumerate(server_ids)}
    hint = torch.full((len(user_ids),), NO_HINT, dtype=torch.int64)
    for entry in body.warm_start or ():
        user = user_index.get(entry.user)
        if user is None:
            continue
        if entry.server is None:
            hint[user] = LOCAL_HINT
        elif entry.server in server_index:
            hint[user] = server_index[entry.server]
    return hint


def _dense_links(
    gains: Sequence[Sequence[float]], columns: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """(users, servers, gains, flat index i M + j) [E] of the positive entries of an N x M
    matrix whose rows all have M values, in (user, server) order: the row-major order of the
    matrix itself, read in one C-level pass (``np.fromiter`` of the chained rows, 1.6x faster
    than ``np.array`` of the nested lists, itself 3x faster than torch.tensor)."""
    values = np.fromiter(chain.from_iterable(gains), dtype=np.float64, count=len(gains) * columns)
    matrix = torch.from_numpy(values)
    flat = torch.nonzero(matrix > 0).flatten()
    return flat // columns, flat % columns, matrix[flat], flat


def _link_form_problems(body: Cell, prefix: str) -> list[tuple[str | None, str]]:
    if body.channel_gains is not None and body.links is not None:
        return [(f"{prefix}links", f"give exactly one of {prefix}channel_gains and {prefix}links, not both")]
    if body.channel_gains is None and body.links is None:
        return [
            (f"{prefix}channel_gains", f"one of {prefix}channel_gains (dense) or {prefix}links (sparse) is required")
        ]
    return []


def _duplicate_ids(ids: list[str], field: str) -> list[tuple[str | None, str]]:
    """Every id that repeats an earlier one (a set's size says whether to look: the error path only)."""
    if len(set(ids)) == len(ids):
        return []
    first_seen: dict[str, int] = {}
    problems: list[tuple[str | None, str]] = []
    for index, identifier in enumerate(ids):
        if identifier in first_seen:
            problems.append(
                (
                    f"{field}[{index}].id",
                    f"{field}[{index}].id {identifier!r} repeats {field}[{first_seen[identifier]}].id; "
                    "ids must be unique",
                )
            )
        else:
            first_seen[identifier] = index
    return problems


def _dense_shape_problems(
    gains: Sequence[Sequence[float]], users: int, servers: int, prefix: str
) -> list[tuple[str | None, str]]:
    field = f"{prefix}channel_gains"
    if len(gains) != users:
        return [(field, f"{field} has {counted(len(gains), 'row')}, expected {users} (one per user)")]
    return [
        (f"{field}[{i}]", f"{field} row {i} has {counted(len(row), 'value')}, expected {servers} (one per server)")
        for i, row in enumerate(gains)
        if len(row) != servers
    ]


def _link_values(links: Sequence[Any], name: str) -> Iterator[Any]:
    """One field of every link, by key in the model's form (dicts) or by attribute in the fast one."""
    read = itemgetter(name) if links and isinstance(links[0], dict) else attrgetter(name)
    return map(read, links)


def _sparse_links(
    links: Sequence[Any], user_ids: list[str], server_ids: list[str], prefix: str
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """(users, servers, gains, index in ``links``) [E] of the positive-gain links, in (user,
    server) order; 422 naming every unknown id and repeated pair. Ids are mapped by one dict
    lookup per link, in C (``map`` of the dict's ``get`` over an item getter, into
    ``np.fromiter``), and the one sort of the request's links (none when they come in order)
    both orders them and finds repeats, with no per-link Python loop body."""
    user_index = {uid: i for i, uid in enumerate(user_ids)}
    server_index = {sid: j for j, sid in enumerate(server_ids)}
    users, servers = (
        torch.from_numpy(
            np.fromiter(map(index.get, _link_values(links, end), repeat(-1)), dtype=np.int64, count=len(links))
        )
        for end, index in (("user", user_index), ("server", server_index))
    )
    gains = _floats(_link_values(links, "gain"), len(links))
    key = users * max(len(server_ids), 1) + servers
    order = stable_order(key)
    ordered = key if order is None else key[order]
    unknown = bool((users < 0).any()) or bool((servers < 0).any())
    if unknown or (ordered.shape[0] > 1 and bool((ordered[1:] == ordered[:-1]).any())):
        raise invalid(_sparse_problems(links, user_index, server_index, prefix))
    index = torch.arange(len(links)) if order is None else order
    keep = index[gains[index] > 0]
    return users[keep], servers[keep], gains[keep], keep


def _sparse_problems(
    links: Sequence[Any], user_index: dict[str, int], server_index: dict[str, int], prefix: str
) -> list[tuple[str | None, str]]:
    """Every unknown id and repeated pair of ``links``, in order (the error path only)."""
    seen: dict[tuple[int, int], int] = {}
    problems: list[tuple[str | None, str]] = []
    ends = zip(_link_values(links, "user"), _link_values(links, "server"), strict=True)
    for k, (user, server) in enumerate(ends):
        field = f"{prefix}links[{k}]"
        i, j = user_index.get(user), server_index.get(server)
        if i is None:
            problems.append((f"{field}.user", f"{field}.user {user!r} is not one of the users' ids"))
        if j is None:
            problems.append((f"{field}.server", f"{field}.server {server!r} is not one of the servers' ids"))
        if i is None or j is None:
            continue
        if (i, j) in seen:
            problems.append(
                (
                    field,
                    f"{field} repeats the pair ({user!r}, {server!r}) of {prefix}links[{seen[i, j]}]",
                )
            )
            continue
        seen[i, j] = k
    return problems


def check_solver(name: str, known: list[str], field: str = "solver") -> None:
    if name not in known:
        raise invalid([(field, f"{field} {name!r} is unknown; known solvers: {', '.join(sorted(known))}")])


def bad_request(message: str, status: int = 422, code: ErrorCode | None = None) -> ApiError:
    """An error of the whole body, which no field is at fault for: no details."""
    return ApiError(status, message, code=code)
