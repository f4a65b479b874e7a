import json
import math
import threading

import pytest

from service.core.problem import evaluate, feasibility_violations
from tests.service.api.payloads import dense_body, returned_allocation, sparse_from_dense


@pytest.mark.parametrize("solver", ["lognn", "equal-split", "local-search"])
def test_answer_is_feasible_and_its_delay_is_the_objective_of_the_returned_numbers(client, solver):
    body = dense_body(9, 3, seed=1, solver=solver)
    response = client.post("/allocate", json=body)
    assert response.status_code == 200, response.text
    answer = response.json()
    assert answer["solver"] == solver
    assert answer["model_version"] == response.headers["X-Model-Version"] == "1"
    scenario, allocation = returned_allocation(body, answer)
    assert feasibility_violations(scenario, allocation) == []
    report = evaluate(scenario, allocation)
    expected = {"mean": report.mean, "total": report.total, "max": report.max, "served": scenario.num_users}
    assert answer["predicted_delay"] == expected
    assert answer["unserved"] == []
    for user, delay in zip(answer["users"], report.per_user.tolist(), strict=True):
        assert user["delay"] == delay
        assert user["transmission_delay"] + user["computing_delay"] == pytest.approx(delay, rel=1e-12)
    assert answer["inference_ms"] > 0


def test_equal_split_on_one_link_matches_the_hand_computed_delay(client):
    body = {
        "users": [{"id": "phone", "task_size": 0.5}],
        "servers": [{"id": "edge", "cpu": 2.0}],
        "channel_gains": [[1.0]],
        "solver": "equal-split",
    }
    answer = client.post("/allocate", json=body).json()
    assert answer["allocations"] == [{"user": "phone", "server": "edge", "offload": 1.0, "power": 1.0, "cpu": 2.0}]
    rate = math.log2(1 + 1.0 / 1e-9)
    assert answer["predicted_delay"]["mean"] == pytest.approx(0.5 / rate + 0.5 / 2.0, rel=1e-12)
    assert answer["users"][0]["transmission_delay"] == pytest.approx(0.5 / rate, rel=1e-12)


def test_dense_and_sparse_give_the_same_answer(client):
    dense = dense_body(8, 4, seed=2)
    dense["channel_gains"][3][1] = 0.0
    dense["channel_gains"][5][0] = 0.0
    sparse = sparse_from_dense(dense)
    first, second = client.post("/allocate", json=dense).json(), client.post("/allocate", json=sparse).json()
    first.pop("inference_ms"), second.pop("inference_ms")
    assert first == second
    assert not any(a["user"] == "u3" and a["server"] == "s1" for a in first["allocations"])


def test_omitted_links_are_zero_and_listed_links_carry_something(client):
    body = dense_body(6, 3, seed=3)
    answer = client.post("/allocate", json=body).json()
    for link in answer["allocations"]:
        assert link["offload"] > 0 or link["power"] > 0 or link["cpu"] > 0
    per_user = {}
    for link in answer["allocations"]:
        per_user[link["user"]] = per_user.get(link["user"], 0.0) + link["offload"]
    assert per_user.keys() == {u["id"] for u in body["users"]}
    assert all(abs(total - 1) <= 1e-9 for total in per_user.values())


def test_params_in_real_units_are_honoured(client):
    body = dense_body(4, 2, seed=4, solver="equal-split")
    body["params"] = {"bandwidth": 2e6, "noise_power": 1e-13, "cycles_per_bit": 100.0, "p_max": 0.5}
    answer = client.post("/allocate", json=body).json()
    assert all(link["power"] <= 0.5 for link in answer["allocations"])
    scenario, allocation = returned_allocation(body, answer)
    assert answer["predicted_delay"]["mean"] == evaluate(scenario, allocation).mean


def test_request_id_is_echoed_or_made(client):
    response = client.get("/healthz", headers={"X-Request-ID": "abc-123"})
    assert response.headers["X-Request-ID"] == "abc-123"
    assert len(client.get("/healthz").headers["X-Request-ID"]) == 32


def test_successful_calls_feed_the_recent_traffic_buffer(make_client):
    client = make_client(recent_traffic=2)
    service = client.app.state.service
    for seed in range(3):
        assert client.post("/allocate", json=dense_body(3, 2, seed=seed)).status_code == 200
    assert len(service.recent_traffic) == 2
    assert service.recent_traffic[-1].num_users == 3


def test_configured_solver_time_budgets_reach_the_solver(make_client, monkeypatch):
    import service.solvers.ga as ga

    budgets = []
    real = ga.ga_allocation

    def recording(scenario, *, seed=0, time_budget_s=None):
        budgets.append(time_budget_s)
        return real(scenario, seed=seed, time_budget_s=time_budget_s)

    monkeypatch.setattr(ga, "ga_allocation", recording)
    # Threads (no solver processes), so the recording stand-in runs where the test sees it.
    client = make_client(solver_time_budgets={"ga": 0.05}, solver_processes=False)
    assert client.post("/allocate", json=dense_body(4, 2, seed=3, solver="ga")).status_code == 200
    assert client.post("/allocate", json=dense_body(4, 2, seed=3, solver="equal-split")).status_code == 200
    assert budgets == [0.05]


def test_every_solver_names_a_batch_cells_fields_with_its_index(client):
    cells = [dense_body(4, 2, seed=1, model_version="77", solver=solver) for solver in ("lognn", "equal-split")]
    results = client.post("/allocate/batch", json={"cells": cells}).json()["results"]
    fields = [result["error"]["details"][0]["field"] for result in results]
    assert fields == ["cells[0].model_version", "cells[1].model_version"]


def test_a_small_body_is_prepared_on_the_event_loop_and_a_large_one_on_a_solver_thread(client, monkeypatch):
    from service.api import allocate

    threads: list[str] = []
    prepare = allocate._prepare

    def recording(service, raw):
        threads.append(threading.current_thread().name)
        return prepare(service, raw)

    monkeypatch.setattr(allocate, "_prepare", recording)
    small = dense_body(4, 2)
    text = json.dumps(small).encode()
    # Whitespace is legal JSON: the same cell, padded past the inline limit.
    padded = text[:-1] + b" " * (allocate.INLINE_PREPARE_BYTES + 1 - len(text)) + b"}"
    assert client.post("/allocate", json=small).status_code == 200
    assert client.post("/allocate", content=padded, headers={"Content-Type": "application/json"}).status_code == 200
    loop_thread, solver_thread = threads
    assert not loop_thread.startswith("solver_")
    assert solver_thread.startswith("solver_")
