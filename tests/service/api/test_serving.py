"""The /allocate request path under concurrency: micro-batching, solver isolation, admission,
limits by work and switching solvers off."""

import threading
import time

import pytest
import torch

from service.core.data import FAMILIES
from service.core.data.families import NeighbourLinks, SpatialCell
from service.core.problem import evaluate, feasibility_violations
from tests.conftest import wait_until

from .payloads import dense_body, returned_allocation
from .test_operations import scrape


def large_sparse_body(users: int, servers: int, per_user: int, seed: int = 0) -> dict:
    """An urban cell in SI units where every user lists its ``per_user`` nearest servers."""
    links = NeighbourLinks(radius_probability=0.0, nearest=(per_user, per_user), max_links=per_user)
    scenario = SpatialCell(links=links, site_spacing_m=(200.0, 200.0))(
        users, servers, torch.Generator().manual_seed(seed)
    )
    params = scenario.params
    return {
        "users": [{"id": f"u{i}", "task_size": d} for i, d in enumerate(scenario.task_size.tolist())],
        "servers": [{"id": f"s{j}", "cpu": f} for j, f in enumerate(scenario.cpu.tolist())],
        "links": [
            {"user": f"u{i}", "server": f"s{j}", "gain": g}
            for i, j, g in zip(scenario.link_user.tolist(), scenario.link_server.tolist(), scenario.gain.tolist())
        ],
        "params": {
            "bandwidth": params.bandwidth,
            "noise_power": params.noise_power,
            "cycles_per_bit": params.cycles_per_bit,
            "p_max": params.p_max,
        },
    }


def family_body(family: str, seed: int) -> dict:
    scenario = FAMILIES[family](torch.Generator().manual_seed(seed), num_servers=4)
    params = scenario.params
    return {
        "users": [
            {"id": f"u{i}", "task_size": d, **({"local_cpu": f} if f > 0 else {})}
            for i, (d, f) in enumerate(zip(scenario.task_size.tolist(), scenario.local_cpu.tolist()))
        ],
        "servers": [{"id": f"s{j}", "cpu": f} for j, f in enumerate(scenario.cpu.tolist())],
        "channel_gains": scenario.dense_gain().tolist(),
        "params": {
            "bandwidth": params.bandwidth,
            "noise_power": params.noise_power,
            "cycles_per_bit": params.cycles_per_bit,
            "p_max": params.p_max,
        },
    }


def carried(answer: dict) -> dict:
    """(user, server) -> offload of every allocation row: the association of an answer."""
    return {(row["user"], row["server"]): row["offload"] for row in answer["allocations"]}


def test_micro_batched_concurrent_requests_get_the_answers_they_get_alone(make_client):
    client = make_client(batch_window_ms=200, max_concurrent_requests=16)
    bodies = [family_body(family, seed) for seed in range(2) for family in ("paper", "pathloss", "sparse", "hotspots")]
    alone = [client.post("/allocate", json=body).json() for body in bodies]
    batcher = client.app.state.service.solving.batcher
    batches_before, cells_before = batcher.batches, batcher.cells
    together: list = [None] * len(bodies)
    start = threading.Barrier(len(bodies))

    def post(index: int) -> None:
        start.wait()
        together[index] = client.post("/allocate", json=bodies[index]).json()

    threads = [threading.Thread(target=post, args=(index,)) for index in range(len(bodies))]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(30)
    batches, cells = batcher.batches - batches_before, batcher.cells - cells_before
    assert cells == len(bodies) and batches < cells  # some requests really shared a forward pass
    for single, batched in zip(alone, together, strict=True):
        assert carried(batched).keys() == carried(single).keys()
        assert batched["predicted_delay"]["mean"] == pytest.approx(single["predicted_delay"]["mean"], rel=1e-6)
        assert batched["pipeline"] == single["pipeline"]


def test_the_batch_endpoint_and_single_calls_agree(client):
    bodies = [family_body("pathloss", seed) for seed in range(3)]
    results = client.post("/allocate/batch", json={"cells": bodies}).json()["results"]
    for body, batched in zip(bodies, results, strict=True):
        single = client.post("/allocate", json=body).json()
        assert carried(batched).keys() == carried(single).keys()
        assert batched["predicted_delay"]["mean"] == pytest.approx(single["predicted_delay"]["mean"], rel=1e-6)


def test_a_city_scale_sparse_cell_is_admitted_by_default_and_answered_feasibly(client):
    body = large_sparse_body(3000, 1000, 16)
    assert len(body["links"]) == 48_000
    response = client.post("/allocate", json=body)
    assert response.status_code == 200, response.text[:500]
    answer = response.json()
    scenario, allocation = returned_allocation(body, answer)
    assert feasibility_violations(scenario, allocation) == []
    assert answer["predicted_delay"]["mean"] == pytest.approx(evaluate(scenario, allocation).mean, rel=1e-9)


def test_links_not_shape_bound_the_cell(make_client):
    client = make_client(max_links=40)
    assert client.post("/allocate", json=large_sparse_body(20, 10, 2)).status_code == 200
    too_many = client.post("/allocate", json=large_sparse_body(50, 10, 1))
    assert too_many.status_code == 413
    assert "links" in too_many.json()["error"]["message"]


def test_a_solver_switched_off_is_refused_by_name(make_client):
    client = make_client(solvers_enabled=["lognn", "local-search", "equal-split"])
    response = client.post("/allocate", json=dense_body(4, 2, solver="ga"))
    assert response.status_code == 422
    assert "'ga' is unknown" in response.json()["error"]["message"]
    assert client.post("/allocate", json=dense_body(4, 2)).status_code == 200


def test_an_overloaded_service_stays_ready_and_shows_its_queue_while_admission_refuses(make_client):
    client = make_client(max_concurrent_requests=1, queue_length=0)
    service = client.app.state.service
    release, entered = threading.Event(), threading.Event()
    solve = service.solving.solve_lognn_together

    def slow_solve(requests):
        entered.set()
        release.wait(10)
        return solve(requests)

    service.solving.solve_lognn_together = slow_solve
    worker = threading.Thread(target=lambda: client.post("/allocate", json=dense_body(4, 2)))
    worker.start()
    try:
        assert entered.wait(10)
        ready = client.get("/readyz")
        refused = client.post("/allocate", json=dense_body(4, 2))
        samples = scrape(client)
    finally:
        release.set()
        worker.join(10)
    assert ready.status_code == 200
    assert refused.status_code == 429 and int(refused.headers["Retry-After"]) >= 1
    allocate = (("queue", "/allocate"),)
    assert samples[("lognn_admission_in_flight", allocate)] == 1.0
    assert samples[("lognn_admission_waiting", allocate)] == 0.0
    assert samples[("lognn_admission_slots", allocate)] == 1.0
    assert samples[("lognn_admission_queue_length", allocate)] == 0.0
    assert ("lognn_admission_slots", (("queue", "solver=local-search"),)) in samples
    assert scrape(client)[("lognn_admission_in_flight", allocate)] == 0.0


@pytest.mark.live  # two solver processes
def test_lognn_answers_while_slow_iterative_solvers_run_in_their_own_processes(make_client):
    client = make_client()
    slow = [
        dense_body(60, 20, seed=5, solver="ga", time_budget_ms=4000),
        {**large_sparse_body(400, 100, 8), "solver": "local-search", "time_budget_ms": 4000},
    ]
    done: dict = {}

    def run_slow(body: dict) -> None:
        response = client.post("/allocate", json=body)
        done[body["solver"]] = (time.perf_counter(), response.status_code)

    threads = [threading.Thread(target=run_slow, args=(body,)) for body in slow]
    for thread in threads:
        thread.start()
    admissions = client.app.state.service.solving.pool.admissions
    wait_until(lambda: all(admissions[b["solver"]].in_flight for b in slow), 60, "both slow solves hold a slot")
    answers = [client.post("/allocate", json=dense_body(6, 2, seed=seed)) for seed in range(5)]
    finished = time.perf_counter()
    for thread in threads:
        thread.join(60)
    assert all(answer.status_code == 200 for answer in answers)
    assert {solver: status for solver, (_, status) in done.items()} == {"ga": 200, "local-search": 200}
    # Every lognn answer came back while both slow solves were still running.
    assert finished < min(moment for moment, _ in done.values())


@pytest.mark.live  # a solver process
def test_a_second_request_for_a_busy_solver_waits_in_its_queue_then_gets_a_429(make_client):
    client = make_client(solver_concurrency={"ga": 1}, solver_queue_wait_ms=300)
    slow = dense_body(30, 10, seed=5, solver="ga", time_budget_ms=3000)
    first: dict = {}
    worker = threading.Thread(target=lambda: first.update(response=client.post("/allocate", json=slow)))
    worker.start()
    ga = client.app.state.service.solving.pool.admissions["ga"]
    wait_until(lambda: ga.in_flight == 1, 60, "the first GA request holds the solver's one slot")
    refused = client.post("/allocate", json=slow)
    worker.join(60)
    assert refused.status_code == 429 and int(refused.headers["Retry-After"]) >= 1
    assert "solver=ga" in refused.json()["error"]["message"]
    assert first["response"].status_code == 200
