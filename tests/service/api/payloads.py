"""Request bodies for the API tests, small enough to check by hand."""

import torch

from service.core.data import paper_scenario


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
