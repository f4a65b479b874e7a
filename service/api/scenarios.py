"""From a validated :class:`AllocateRequest` to a :class:`Scenario`, with the checks pydantic cannot do.

pydantic has already checked types, signs and finiteness. Here come the size limits (413),
the cross-field rules (one link form, unique ids, matrix shape, known link ends) and the
mapping between ids and tensor indices. Users with no positive-gain link and no local CPU
are unserved: they are left out of the scenario and listed in the answer (docs/API.md).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch

from service.api.errors import ApiError, invalid
from service.api.schemas import AllocateRequest, UserIn
from service.core.problem import NumericalRangeError, Params, Scenario
from service.settings import Settings

# A warm start's "no hint" for a user, and its "computes locally" (solvers.base.SolverContext).
NO_HINT = -2
LOCAL_HINT = -1


@dataclass(frozen=True)
class ParsedScenario:
    """The core's scenario of one request and how its indices map back to the request.

    ``user_ids`` and ``user_positions`` are the served users (in scenario order) and their
    positions in ``users``; ``link_fields`` names each scenario link's place in the body.
    ``warm_start`` is [N] server index per served user, -1 local, -2 no hint, or None.
    """

    scenario: Scenario
    user_ids: list[str]
    server_ids: list[str]
    unserved: list[str]
    user_positions: list[int]
    link_fields: list[str]
    prefix: str = ""
    warm_start: torch.Tensor | None = None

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
        return self.link_fields[index] if index < len(self.link_fields) else None


def read_scenario(body: AllocateRequest, settings: Settings, prefix: str = "") -> ParsedScenario:
    """Check ``body`` against the limits and the contract's rules; raises :class:`ApiError` (413 or 422)."""
    check_limits(body, settings, prefix)
    problems = _link_form_problems(body, prefix)
    problems += _duplicate_ids(body.users, f"{prefix}users") + _duplicate_ids(body.servers, f"{prefix}servers")
    if problems:
        raise invalid(problems)
    server_ids = [server.id for server in body.servers]
    if body.channel_gains is not None:
        problems = _dense_shape_problems(body.channel_gains, len(body.users), len(server_ids), prefix)
        if problems:
            raise invalid(problems)
        users, servers, gains, fields = _dense_links(body.channel_gains, prefix)
    else:
        users, servers, gains, fields, problems = _sparse_links(body, server_ids, prefix)
        if problems:
            raise invalid(problems)
    return _served_scenario(body, server_ids, users, servers, gains, fields, prefix)


def check_limits(body: AllocateRequest, settings: Settings, prefix: str = "") -> None:
    """413 when a cell is over the configured users, servers or links."""
    link_entries = len(body.users) * len(body.servers) if body.channel_gains is not None else len(body.links or ())
    limits = [
        ("users", len(body.users), settings.max_users),
        ("servers", len(body.servers), settings.max_servers),
        ("channel_gains" if body.channel_gains is not None else "links", link_entries, settings.max_links),
    ]
    problems: list[tuple[str | None, str]] = [
        (f"{prefix}{name}", f"{prefix}{name} has {count} entries, the limit is {limit}")
        for name, count, limit in limits
        if count > limit
    ]
    if problems:
        raise invalid(problems, status=413)


def _served_scenario(
    body: AllocateRequest,
    server_ids: list[str],
    users: torch.Tensor,
    servers: torch.Tensor,
    gains: torch.Tensor,
    fields: list[str],
    prefix: str,
) -> ParsedScenario:
    """The scenario of the served users: linked users and users with a local CPU."""
    local = torch.tensor([user.local_cpu or 0.0 for user in body.users], dtype=torch.float64)
    linked = torch.zeros(len(body.users), dtype=torch.bool)
    linked[users] = True
    served = linked | (local > 0)
    positions = torch.nonzero(served).flatten()
    renumber = torch.full((len(body.users),), -1, dtype=torch.int64)
    renumber[positions] = torch.arange(positions.shape[0])
    task = torch.tensor([user.task_size for user in body.users], dtype=torch.float64)[positions]
    cpu = torch.tensor([server.cpu for server in body.servers], dtype=torch.float64)
    params = Params(**body.params.model_dump()) if body.params else Params()
    scenario = Scenario.from_links(task, cpu, renumber[users], servers, gains, params, local[positions])
    order = torch.argsort(renumber[users] * max(len(server_ids), 1) + servers, stable=True).tolist()
    user_ids = [body.users[i].id for i in positions.tolist()]
    unserved = [user.id for user, ok in zip(body.users, served.tolist(), strict=True) if not ok]
    parsed = ParsedScenario(
        scenario, user_ids, server_ids, unserved, positions.tolist(), [fields[k] for k in order], prefix
    )
    if body.warm_start:
        return _with_warm_start(parsed, body)
    return parsed


def _with_warm_start(parsed: ParsedScenario, body: AllocateRequest) -> ParsedScenario:
    """The warm start as server indices of the served users; unknown ids are ignored."""
    user_index = {uid: i for i, uid in enumerate(parsed.user_ids)}
    server_index = {sid: j for j, sid in enumerate(parsed.server_ids)}
    hint = torch.full((len(parsed.user_ids),), NO_HINT, dtype=torch.int64)
    for entry in body.warm_start or ():
        user = user_index.get(entry.user)
        if user is None:
            continue
        if entry.server is None:
            hint[user] = LOCAL_HINT
        elif entry.server in server_index:
            hint[user] = server_index[entry.server]
    return ParsedScenario(
        parsed.scenario,
        parsed.user_ids,
        parsed.server_ids,
        parsed.unserved,
        parsed.user_positions,
        parsed.link_fields,
        parsed.prefix,
        hint,
    )


def _dense_links(gains: list[list[float]], prefix: str) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, list[str]]:
    matrix = torch.tensor(gains, dtype=torch.float64)
    users, servers = torch.nonzero(matrix > 0, as_tuple=True)
    fields = [f"{prefix}channel_gains[{i}][{j}]" for i, j in zip(users.tolist(), servers.tolist(), strict=True)]
    return users, servers, matrix[users, servers], fields


def _link_form_problems(body: AllocateRequest, prefix: str) -> list[tuple[str | None, str]]:
    if body.channel_gains is not None and body.links is not None:
        return [(f"{prefix}links", f"give exactly one of {prefix}channel_gains and {prefix}links, not both")]
    if body.channel_gains is None and body.links is None:
        return [
            (f"{prefix}channel_gains", f"one of {prefix}channel_gains (dense) or {prefix}links (sparse) is required")
        ]
    return []


def _duplicate_ids(items: Sequence[UserIn] | Sequence, field: str) -> list[tuple[str | None, str]]:
    first_seen: dict[str, int] = {}
    problems: list[tuple[str | None, str]] = []
    for index, item in enumerate(items):
        if item.id in first_seen:
            problems.append(
                (
                    f"{field}[{index}].id",
                    f"{field}[{index}].id {item.id!r} repeats {field}[{first_seen[item.id]}].id; ids must be unique",
                )
            )
        else:
            first_seen[item.id] = index
    return problems


def _dense_shape_problems(
    gains: list[list[float]], users: int, servers: int, prefix: str
) -> list[tuple[str | None, str]]:
    field = f"{prefix}channel_gains"
    if len(gains) != users:
        return [(field, f"{field} has {len(gains)} rows, expected {users} (one per user)")]
    return [
        (f"{field}[{i}]", f"{field} row {i} has {len(row)} values, expected {servers} (one per server)")
        for i, row in enumerate(gains)
        if len(row) != servers
    ]


def _sparse_links(
    body: AllocateRequest, server_ids: list[str], prefix: str
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, list[str], list[tuple[str | None, str]]]:
    user_index = {user.id: i for i, user in enumerate(body.users)}
    server_index = {sid: j for j, sid in enumerate(server_ids)}
    seen: dict[tuple[int, int], int] = {}
    users, servers, gains, fields = [], [], [], []
    problems: list[tuple[str | None, str]] = []
    for k, link in enumerate(body.links or ()):
        field = f"{prefix}links[{k}]"
        i, j = user_index.get(link.user), server_index.get(link.server)
        if i is None:
            problems.append((f"{field}.user", f"{field}.user {link.user!r} is not one of the users' ids"))
        if j is None:
            problems.append((f"{field}.server", f"{field}.server {link.server!r} is not one of the servers' ids"))
        if i is None or j is None:
            continue
        if (i, j) in seen:
            problems.append(
                (field, f"{field} repeats the pair ({link.user!r}, {link.server!r}) of {prefix}links[{seen[i, j]}]")
            )
            continue
        seen[i, j] = k
        if link.gain > 0:
            users.append(i)
            servers.append(j)
            gains.append(link.gain)
            fields.append(f"{field}.gain")
    return (
        torch.tensor(users, dtype=torch.int64),
        torch.tensor(servers, dtype=torch.int64),
        torch.tensor(gains, dtype=torch.float64),
        fields,
        problems,
    )


def check_solver(name: str, known: list[str], field: str = "solver") -> None:
    if name not in known:
        raise invalid([(field, f"{field} {name!r} is unknown; known solvers: {', '.join(sorted(known))}")])


def bad_request(message: str, status: int = 422, code: str | None = None) -> ApiError:
    return ApiError(status, message, code=code, details=[{"field": None, "message": message}])
