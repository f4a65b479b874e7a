"""From a validated :class:`AllocateRequest` to a :class:`Scenario`, with the checks pydantic cannot do.

pydantic has already checked types, signs and finiteness. Here come the size limits (413),
the cross-field rules (one link form, unique ids, matrix shape, known link ends, a usable
link per user) and the mapping between ids and tensor indices.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from service.api.errors import ApiError, invalid
from service.api.schemas import AllocateRequest
from service.core.problem import Params, Scenario
from service.settings import Settings


@dataclass(frozen=True)
class ParsedScenario:
    scenario: Scenario
    user_ids: list[str]
    server_ids: list[str]


def read_scenario(body: AllocateRequest, settings: Settings, prefix: str = "") -> ParsedScenario:
    """Check ``body`` against the limits and the SPEC rules; raises :class:`ApiError` (413 or 422)."""
    _check_limits(body, settings, prefix)
    problems = _link_form_problems(body, prefix)
    problems += _duplicate_ids(body.users, f"{prefix}users") + _duplicate_ids(body.servers, f"{prefix}servers")
    if problems:
        raise invalid(problems)
    user_ids = [user.id for user in body.users]
    server_ids = [server.id for server in body.servers]
    params = Params(**body.params.model_dump()) if body.params else Params()
    task = [user.task_size for user in body.users]
    cpu = [server.cpu for server in body.servers]
    if body.channel_gains is not None:
        problems = _dense_shape_problems(body.channel_gains, len(user_ids), len(server_ids), prefix)
        if problems:
            raise invalid(problems)
        scenario = Scenario.from_dense(task, cpu, body.channel_gains, params)
    else:
        triples, problems = _sparse_links(body, user_ids, server_ids, prefix)
        if problems:
            raise invalid(problems)
        scenario = Scenario.from_links(task, cpu, triples, params)
    unlinked = torch.nonzero(~(scenario.gain > 0).any(-1)).flatten().tolist()
    if unlinked:
        raise invalid(
            [
                (f"{prefix}users[{i}]", f"user {user_ids[i]!r} ({prefix}users[{i}]) has no link with positive gain")
                for i in unlinked
            ]
        )
    return ParsedScenario(scenario, user_ids, server_ids)


def _check_limits(body: AllocateRequest, settings: Settings, prefix: str) -> None:
    link_entries = len(body.users) * len(body.servers) if body.channel_gains is not None else len(body.links or ())
    limits = [
        ("users", len(body.users), settings.max_users),
        ("servers", len(body.servers), settings.max_servers),
        ("channel_gains" if body.channel_gains is not None else "links", link_entries, settings.max_links),
    ]
    problems = [
        (f"{prefix}{name}", f"{prefix}{name} has {count} entries, the limit is {limit}")
        for name, count, limit in limits
        if count > limit
    ]
    if problems:
        raise invalid(problems, status=413)


def _link_form_problems(body: AllocateRequest, prefix: str) -> list[tuple[str | None, str]]:
    if body.channel_gains is not None and body.links is not None:
        return [(f"{prefix}links", f"give exactly one of {prefix}channel_gains and {prefix}links, not both")]
    if body.channel_gains is None and body.links is None:
        return [
            (f"{prefix}channel_gains", f"one of {prefix}channel_gains (dense) or {prefix}links (sparse) is required")
        ]
    return []


def _duplicate_ids(items, field: str) -> list[tuple[str, str]]:
    first_seen: dict[str, int] = {}
    problems = []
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


def _dense_shape_problems(gains: list[list[float]], users: int, servers: int, prefix: str) -> list[tuple[str, str]]:
    field = f"{prefix}channel_gains"
    if len(gains) != users:
        return [(field, f"{field} has {len(gains)} rows, expected {users} (one per user)")]
    return [
        (f"{field}[{i}]", f"{field} row {i} has {len(row)} values, expected {servers} (one per server)")
        for i, row in enumerate(gains)
        if len(row) != servers
    ]


def _sparse_links(
    body: AllocateRequest, user_ids: list[str], server_ids: list[str], prefix: str
) -> tuple[list[tuple[int, int, float]], list[tuple[str, str]]]:
    user_index = {uid: i for i, uid in enumerate(user_ids)}
    server_index = {sid: j for j, sid in enumerate(server_ids)}
    seen: dict[tuple[int, int], int] = {}
    triples, problems = [], []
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
        triples.append((i, j, link.gain))
    return triples, problems


def check_solver(name: str, known: list[str], field: str = "solver") -> None:
    if name not in known:
        raise invalid([(field, f"{field} {name!r} is unknown; known solvers: {', '.join(sorted(known))}")])


def bad_request(message: str, status: int = 422, code: str | None = None) -> ApiError:
    return ApiError(status, message, code=code, details=[{"field": None, "message": message}])
