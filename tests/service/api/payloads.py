"""Request bodies for the API tests, small enough to check by hand."""

import torch

from service.core.data import paper_scenario
from service.core.problem import Allocation, Params, Scenario


def dense_body(users: int = 4, servers: int = 2, seed: int = 0, **extra) -> dict:
    scenario = paper_scenario(users, servers, torch.Generator().manual_seed(seed))
    return {
        "users": [{"id": f"u{i}", "task_size": d} for i, d in enumerate(scenario.task_size.tolist())],
        "servers": [{"id": f"s{j}", "cpu": f} for j, f in enumerate(scenario.cpu.tolist())],
        "channel_gains": scenario.dense_gain().tolist(),
        **extra,
    }


def sparse_from_dense(body: dict) -> dict:
    links = [
        {"user": body["users"][i]["id"], "server": body["servers"][j]["id"], "gain": gain}
        for i, row in enumerate(body["channel_gains"])
        for j, gain in enumerate(row)
        if gain > 0
    ]
    sparse = {key: value for key, value in body.items() if key != "channel_gains"}
    return {**sparse, "links": links}


def returned_allocation(body: dict, answer: dict) -> tuple[Scenario, Allocation]:
    """The scenario of ``body`` (served users only) and the allocation made of exactly the
    numbers in ``answer``: link rows, and local rows (``"server": null``)."""
    unserved = set(answer.get("unserved", []))
    served = [u for u in body["users"] if u["id"] not in unserved]
    users = {u["id"]: i for i, u in enumerate(served)}
    servers = {s["id"]: j for j, s in enumerate(body["servers"])}
    gains = torch.zeros(len(served), len(servers), dtype=torch.float64)
    if "channel_gains" in body:
        rows = [row for user, row in zip(body["users"], body["channel_gains"], strict=True) if user["id"] in users]
        gains = torch.tensor(rows, dtype=torch.float64).reshape(len(served), len(servers))
    else:
        for link in body["links"]:
            if link["user"] in users:
                gains[users[link["user"]], servers[link["server"]]] = link["gain"]
    scenario = Scenario.from_dense(
        [u["task_size"] for u in served],
        [s["cpu"] for s in body["servers"]],
        gains,
        Params(**body.get("params", {})),
        [u.get("local_cpu", 0.0) for u in served],
    )
    pairs = zip(scenario.link_user.tolist(), scenario.link_server.tolist(), strict=True)
    position = {pair: k for k, pair in enumerate(pairs)}
    parts = {name: torch.zeros(scenario.num_links, dtype=torch.float64) for name in ("offload", "power", "cpu")}
    local = torch.zeros(scenario.num_users, dtype=torch.float64)
    for row in answer["allocations"]:
        if row["server"] is None:
            local[users[row["user"]]] = row["offload"]
            continue
        k = position[(users[row["user"]], servers[row["server"]])]
        for name in parts:
            parts[name][k] = row[name]
    return scenario, Allocation(parts["offload"], parts["power"], parts["cpu"], local)
