"""An independent judge of /allocate answers, written with plain loops over the request's JSON.

It shares no code with the service: it rebuilds the cell from the request body (dense or
sparse, params defaulted as docs/API.md says), checks every constraint of docs/API.md
on the returned numbers, and recomputes every user's delay from the formulas of docs/API.md in exact
rational arithmetic (only the rate's logarithm is a float), so its figures do not depend
on the cell's units. A sound answer is feasible, finite, serves every served user with a
positive delay, and reports the delays the judge recomputes.
"""

from __future__ import annotations

import math
import re
from fractions import Fraction

# The paper's defaults (docs/API.md), restated here so the judge does not import the service.
DEFAULT_PARAMS = {"bandwidth": 1.0, "noise_power": 1e-9, "cycles_per_bit": 1.0, "p_max": 1.0}
# The feasibility tolerance of the documented constraints, relative.
TOLERANCE = 1e-9
# How close a reported delay must be to the recomputed one, relative.
DELAY_REL_TOL = 1e-8


def base_cell(
    tasks=(0.5, 0.7), cpus=(1.0, 0.8), gains=((0.3, 0.1), (0.2, 0.5)), local=None, params=None, solver="lognn"
) -> dict:
    """A small dense cell: users u0.., servers s0..; ``local`` is one local_cpu per user (or None)."""
    users = [{"id": f"u{i}", "task_size": task} for i, task in enumerate(tasks)]
    for user, local_cpu in zip(users, local or (), strict=False):
        if local_cpu is not None:
            user["local_cpu"] = local_cpu
    body = {
        "users": users,
        "servers": [{"id": f"s{j}", "cpu": cpu} for j, cpu in enumerate(cpus)],
        "channel_gains": [list(row) for row in gains],
        "solver": solver,
    }
    if params:
        body["params"] = dict(params)
    return body


def to_sparse(body: dict) -> dict:
    """The same cell with ``links`` (every positive gain) instead of ``channel_gains``."""
    links = [
        {"user": body["users"][i]["id"], "server": body["servers"][j]["id"], "gain": gain}
        for i, row in enumerate(body["channel_gains"])
        for j, gain in enumerate(row)
        if gain > 0
    ]
    sparse = {key: value for key, value in body.items() if key != "channel_gains"}
    return {**sparse, "links": links}


def link_gains(body: dict) -> dict[tuple[str, str], float]:
    """(user id, server id) → gain, for every positive gain of the body."""
    if body.get("channel_gains") is not None:
        return {
            (body["users"][i]["id"], body["servers"][j]["id"]): gain
            for i, row in enumerate(body["channel_gains"])
            for j, gain in enumerate(row)
            if gain > 0
        }
    return {(link["user"], link["server"]): link["gain"] for link in body.get("links") or () if link["gain"] > 0}


def judge(body: dict, answer: dict) -> list[str]:
    """Every way ``answer`` (a 200 of /allocate for ``body``) is unsound; [] when it is sound."""
    params = {**DEFAULT_PARAMS, **(body.get("params") or {})}
    bandwidth, noise, cycles, p_max = (params[k] for k in ("bandwidth", "noise_power", "cycles_per_bit", "p_max"))
    gains = link_gains(body)
    tasks = {user["id"]: user["task_size"] for user in body["users"]}
    local_cpu = {user["id"]: user.get("local_cpu") or 0.0 for user in body["users"]}
    capacity = {server["id"]: server["cpu"] for server in body["servers"]}
    linked = {user for user, _ in gains}
    served = [user["id"] for user in body["users"] if user["id"] in linked or local_cpu[user["id"]] > 0]
    problems: list[str] = []
    if answer["unserved"] != [user["id"] for user in body["users"] if user["id"] not in served]:
        problems.append(f"unserved is {answer['unserved']}, expected the users without link or local CPU")
    if not answer["allocations"]:
        problems.append("an empty allocation")
    rows = answer["allocations"]
    for row in rows:
        for name in ("offload", "power", "cpu"):
            value = row[name]
            if not (isinstance(value, float | int) and math.isfinite(value) and value >= 0):
                problems.append(f"{row['user']}->{row['server']} {name} is {value!r}, not finite and >= 0")
        if row["server"] is None:
            if local_cpu.get(row["user"], 0.0) <= 0:
                problems.append(f"{row['user']} has a local share but no local CPU")
            elif row["cpu"] != local_cpu[row["user"]] or row["power"] != 0:
                problems.append(f"{row['user']}'s local row has cpu {row['cpu']} / power {row['power']}")
        elif (row["user"], row["server"]) not in gains:
            problems.append(f"{row['user']}->{row['server']} is not a link of the cell")
    if problems:
        return problems
    offload_sum = dict.fromkeys(served, 0.0)
    power_sum = dict.fromkeys(served, 0.0)
    cpu_sum = dict.fromkeys(capacity, 0.0)
    for row in rows:
        if row["user"] not in offload_sum:
            problems.append(f"a row for unserved or unknown user {row['user']}")
            continue
        offload_sum[row["user"]] += row["offload"]
        power_sum[row["user"]] += row["power"]
        if row["server"] is not None:
            cpu_sum[row["server"]] += row["cpu"]
    for user in served:
        if abs(offload_sum[user] - 1.0) > TOLERANCE:
            problems.append(f"{user}'s offloads sum to {offload_sum[user]!r}, not 1")
        if power_sum[user] > p_max * (1 + TOLERANCE):
            problems.append(f"{user}'s powers sum to {power_sum[user]!r} > p_max {p_max!r}")
    for server, used in cpu_sum.items():
        if used > capacity[server] * (1 + TOLERANCE):
            problems.append(f"{server}'s CPU shares sum to {used!r} > {capacity[server]!r}")
    if problems:
        return problems
    return problems + _delay_problems(answer, served, rows, gains, tasks, (bandwidth, noise, cycles))


def recompute_delays(
    rows: list[dict], gains: dict, tasks: dict, bandwidth: float, noise: float, cycles: float
) -> dict[str, tuple[float, float]]:
    """user id → (transmission, computing) from the formulas of docs/API.md, with plain loops.

    Products, sums and quotients are exact (fractions), so no intermediate overflows or
    underflows; only the logarithm of the rate is taken in floats. Every link with power
    interferes at its server; a link with offload 0 adds nothing.
    """
    received: dict[str, list[tuple[str, Fraction]]] = {}
    for row in rows:
        if row["server"] is not None and row["power"] > 0:
            power = Fraction(row["power"]) * Fraction(gains[row["user"], row["server"]])
            received.setdefault(row["server"], []).append((row["user"], power))
    exact: dict[str, list[Fraction | None]] = {}
    for row in rows:
        user, server, share = row["user"], row["server"], row["offload"]
        parts = exact.setdefault(user, [Fraction(0), Fraction(0)])
        if share <= 0:
            continue
        bits = Fraction(tasks[user]) * Fraction(share)
        if server is not None:
            own = Fraction(row["power"]) * Fraction(gains[user, server])
            others = Fraction(0)
            for other, power in received.get(server, ()):
                if other != user:
                    others += power
            rate = Fraction(bandwidth) * Fraction(_log2_1p(own / (others + Fraction(noise))))
            parts[0] = None if rate == 0 or parts[0] is None else parts[0] + bits / rate
        cpu = Fraction(row["cpu"])
        parts[1] = None if cpu == 0 or parts[1] is None else parts[1] + Fraction(cycles) * bits / cpu
    return {user: (_to_float(t), _to_float(c)) for user, (t, c) in exact.items()}


def _log2_1p(sinr: Fraction) -> float:
    """log2(1 + sinr) for an exact sinr, accurate where the float of sinr would under- or overflow."""
    if sinr > 2**1000:
        return math.log2(sinr.numerator) - math.log2(sinr.denominator)
    return math.log1p(float(sinr)) / math.log(2.0)


def _to_float(value: Fraction | None) -> float:
    if value is None:
        return math.inf
    try:
        return float(value)
    except OverflowError:
        return math.inf


def _delay_problems(answer, served, rows, gains, tasks, constants) -> list[str]:
    recomputed = recompute_delays(rows, gains, tasks, *constants)
    reported = {entry["id"]: entry for entry in answer["users"]}
    problems = []
    if sorted(reported) != sorted(served):
        return [f"users lists {sorted(reported)}, expected the served users {sorted(served)}"]
    for user in served:
        transmission, computing = recomputed.get(user, (0.0, 0.0))
        delay = transmission + computing
        entry = reported[user]
        if not (math.isfinite(delay) and delay > 0):
            problems.append(f"{user}'s recomputed delay is {delay!r}, not finite and > 0")
        elif not math.isclose(entry["delay"], delay, rel_tol=DELAY_REL_TOL):
            problems.append(f"{user}'s delay is reported {entry['delay']!r}, recomputed {delay!r}")
    summary = answer["predicted_delay"]
    delays = [reported[user]["delay"] for user in served]
    if not all(math.isfinite(summary[key]) and summary[key] > 0 for key in ("mean", "total", "max")):
        problems.append(f"predicted_delay {summary} is not finite and positive")
    elif not (
        math.isclose(summary["total"], math.fsum(delays), rel_tol=DELAY_REL_TOL)
        and math.isclose(summary["mean"], math.fsum(delays) / len(delays), rel_tol=DELAY_REL_TOL)
        and summary["max"] == max(delays)
        and summary["served"] == len(served)
    ):
        problems.append(f"predicted_delay {summary} does not summarise the users' delays")
    return problems


_INDEX = re.compile(r"\[(\d+)\]")


def field_exists(body: dict, field: str) -> bool:
    """Whether ``field`` (``users[0].task_size``, ``cells[1].params.p_max``) names a place of
    ``body``: every step but the last must exist (the last may be a missing field, or a
    param left to its default). Keys are matched against the body's own keys, so a key with
    digits, dots or brackets in it (``A0A``, ``a.b``) is read as the server wrote it."""
    return _names_a_place(body, field, first=True)


def _names_a_place(node, rest: str, first: bool) -> bool:
    if rest == "":
        return True
    index = _INDEX.match(rest)
    if index:
        position = int(index.group(1))
        return (
            isinstance(node, list)
            and position < len(node)
            and _names_a_place(node[position], rest[index.end() :], False)
        )
    if not first:
        if not rest.startswith("."):
            return False
        rest = rest[1:]
    if not isinstance(node, dict):
        return False
    for key, child in node.items():
        if isinstance(key, str) and rest.startswith(key) and _names_a_place(child, rest[len(key) :], False):
            return True
    if rest.startswith("params") and "params" not in node:
        return _names_a_place({}, rest.removeprefix("params"), False)
    return not any(mark in rest for mark in ".[")
