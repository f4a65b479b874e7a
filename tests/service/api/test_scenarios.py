"""The scenario builder (service.api.scenarios) makes scenarios whose invariants hold by
construction, so the request path no longer runs :meth:`Scenario.check` on them: this file
runs it, on dense and sparse cells with shuffled links, zero gains, local CPUs and unserved
users, and compares every tensor with the scenario built from the body by the core itself."""

from __future__ import annotations

import random

import pytest
import torch

from service.api.scenarios import read_scenario
from service.api.schemas import AllocateRequest
from service.core.problem import Params, Scenario
from service.infra.settings import Settings
from tests.service.api.payloads import dense_body, sparse_from_dense


def cell(users: int, servers: int, seed: int, *, local: bool, unserved: bool) -> dict:
    body = dense_body(users, servers, seed=seed)
    rng = random.Random(seed)
    for i, row in enumerate(body["channel_gains"]):
        for j in range(servers):
            if rng.random() < 0.3:
                row[j] = 0.0
        if unserved and i % 4 == 1:
            body["channel_gains"][i] = [0.0] * servers
    if local:
        for i, user in enumerate(body["users"]):
            if i % 3 == 0:
                user["local_cpu"] = 0.1 + i / 100
    return body


def reference(body: dict) -> tuple[Scenario, list[str]]:
    """The served users' scenario by the core's own dense constructor, and their ids."""
    gains = torch.tensor(body["channel_gains"], dtype=torch.float64)
    local = torch.tensor([user.get("local_cpu") or 0.0 for user in body["users"]], dtype=torch.float64)
    served = torch.nonzero((gains > 0).any(dim=1) | (local > 0)).flatten()
    task = torch.tensor([user["task_size"] for user in body["users"]], dtype=torch.float64)
    cpu = [server["cpu"] for server in body["servers"]]
    scenario = Scenario.from_dense(task[served], cpu, gains[served], Params(), local[served])
    return scenario, [body["users"][i]["id"] for i in served.tolist()]


@pytest.mark.parametrize("sparse", [False, True])
@pytest.mark.parametrize("local, unserved", [(False, False), (True, False), (True, True), (False, True)])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_builder_makes_the_cores_scenario_and_its_invariants_hold(sparse, local, unserved, seed):
    body = cell(13, 5, seed, local=local, unserved=unserved)
    expected, served_ids = reference(body)
    sent = body
    if sparse:
        sent = sparse_from_dense(body)
        random.Random(seed).shuffle(sent["links"])  # the builder sorts them
    parsed = read_scenario(AllocateRequest.model_validate(sent), Settings())
    scenario = parsed.scenario
    scenario.check()  # what the request path used to run on every cell
    assert parsed.user_ids == served_ids
    assert parsed.unserved == [u["id"] for u in body["users"] if u["id"] not in served_ids]
    for name in ("task_size", "cpu", "local_cpu", "link_user", "link_server", "gain"):
        got, want = getattr(scenario, name), getattr(expected, name)
        assert got.dtype == want.dtype, name
        assert torch.equal(got, want), name


def test_sparse_zero_gain_links_are_dropped_and_integers_are_floats():
    body = {
        "users": [{"id": "a", "task_size": 1}, {"id": "b", "task_size": 0.5, "local_cpu": 2}],
        "servers": [{"id": "x", "cpu": 3}, {"id": "y", "cpu": 0.25}],
        "links": [
            {"user": "b", "server": "y", "gain": 1},
            {"user": "a", "server": "y", "gain": 0},
            {"user": "a", "server": "x", "gain": 0.5},
        ],
    }
    parsed = read_scenario(AllocateRequest.model_validate(body), Settings())
    scenario = parsed.scenario
    scenario.check()
    assert scenario.link_user.tolist() == [0, 1] and scenario.link_server.tolist() == [0, 1]
    assert scenario.gain.tolist() == [0.5, 1.0] and scenario.gain.dtype == torch.float64
    assert scenario.task_size.tolist() == [1.0, 0.5] and scenario.local_cpu.tolist() == [0.0, 2.0]
    assert scenario.cpu.dtype == scenario.local_cpu.dtype == torch.float64
    assert parsed.link_origin.tolist() == [2, 0]
