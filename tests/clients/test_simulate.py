"""The dynamic MEC cell and the edge-controller loop, against a scripted fake service."""

from __future__ import annotations

import csv
import json
import math
from dataclasses import replace

import httpx
import numpy as np
import pytest

from clients import LognnClient
from clients.mec_cell import CellConfig, MecCell, path_gain, uniform_scenario
from clients.simulate import ControllerConfig, EdgeController, plot, write_csv


def test_path_gain_follows_the_distance_law_without_shadowing():
    config = CellConfig(ref_gain_db=-30.0, ref_distance_m=1.0, path_loss_exponent=3.0, shadowing_db=0.0)
    gain = path_gain(np.array([1.0, 10.0, 20.0]), config, np.random.default_rng(0))
    assert gain == pytest.approx([1e-3, 1e-6, 1e-6 / 8])


def test_shadowing_is_log_normal_with_the_configured_spread():
    config = CellConfig(shadowing_db=6.0)
    distance = np.full(20_000, 200.0)
    shadowed = path_gain(distance, config, np.random.default_rng(1))
    plain = path_gain(distance, replace(config, shadowing_db=0.0), np.random.default_rng(1))
    spread_db = 10 * np.log10(shadowed / plain)
    assert abs(spread_db.mean()) < 0.2 and spread_db.std() == pytest.approx(6.0, rel=0.03)


def test_users_walk_towards_their_waypoints_and_stay_in_the_area():
    config = CellConfig(area_m=300.0, roam_margin_m=0.0, speed_mps=(5.0, 20.0))
    cell = MecCell(40, 5, config=config, seed=3)
    for _ in range(200):
        before, waypoint, speed = cell.user_pos.copy(), cell.waypoint.copy(), cell.speed.copy()
        cell.move_users()
        moved = np.linalg.norm(cell.user_pos - before, axis=1)
        expected = np.minimum(speed, np.linalg.norm(waypoint - before, axis=1))
        assert moved == pytest.approx(expected)
        assert ((cell.user_pos >= 0) & (cell.user_pos <= 300.0)).all()


def test_steady_fleet_balances_arrivals_and_departures():
    config = CellConfig.steady_fleet(8, arrival_prob=0.2)
    assert config.departure_prob == pytest.approx(0.025) and config.max_servers == 16
    cell = MecCell(10, 8, config=config, seed=0)
    counts = []
    for _ in range(2000):
        cell.churn_servers()
        counts.append(cell.num_servers)
    assert 6 <= np.mean(counts) <= 10
    with pytest.raises(ValueError):
        CellConfig(arrival_prob=1.5)


def test_drones_come_and_go_but_one_always_stays():
    config = CellConfig(arrival_prob=0.5, departure_prob=0.6, max_servers=4)
    cell = MecCell(10, 3, config=config, seed=5)
    seen_counts, ids = set(), set(cell.server_ids)
    for _ in range(300):
        arrived, _ = cell.churn_servers()
        assert set(arrived).isdisjoint(ids)  # a new drone never reuses an id
        ids |= set(arrived)
        assert 1 <= cell.num_servers <= 4 and len(cell.server_cpu) == len(cell.server_pos) == cell.num_servers
        seen_counts.add(cell.num_servers)
    assert {1, 4} <= seen_counts


def test_links_respect_coverage_and_users_beyond_it_have_none():
    config = CellConfig(area_m=2000.0, coverage_m=300.0, roam_margin_m=300.0)
    cell = MecCell(50, 6, config=config, seed=7)
    uncovered = 0
    for _ in range(10):
        cell.step()
        gain = cell.gains()
        horizontal = np.linalg.norm(cell.user_pos[:, None] - cell.server_pos[None], axis=2)
        assert ((gain > 0) == (horizontal <= 300.0)).all()
        uncovered += int((gain == 0).all(axis=1).sum())
    assert uncovered > 0


def test_some_devices_have_a_cpu_and_an_uncovered_one_without_is_unserved():
    cell = MecCell(200, 1, config=CellConfig(local_cpu_share=0.5, coverage_m=200.0), seed=4)
    low, high = CellConfig().local_cpu_hz
    body = cell.request().body()
    with_cpu = [user for user in body["users"] if "local_cpu" in user]
    assert 60 < len(with_cpu) < 140 and all(low <= user["local_cpu"] <= high for user in with_cpu)
    linked = {link["user"] for link in body["links"]}
    unserved = [u["id"] for u in body["users"] if u["id"] not in linked and "local_cpu" not in u]
    assert unserved  # one drone covering 200 m of a 1 km square leaves many users out
    no_cpus = MecCell(20, 2, config=CellConfig(local_cpu_share=0.0), seed=1).request().body()
    assert all(user.keys() == {"id", "task_size"} for user in no_cpus["users"])


def test_a_regime_shift_changes_the_physics_from_the_next_slot():
    cell = MecCell(5, 2, seed=0)
    cell.reconfigure(path_loss_exponent=3.5)
    assert cell.config.path_loss_exponent == 3.5 and cell.config.coverage_m == CellConfig().coverage_m


def test_request_is_sparse_in_real_units_and_reproducible():
    first, second = MecCell(12, 4, seed=11), MecCell(12, 4, seed=11)
    for cell in (first, second):
        cell.step()
    body = first.request().body()
    assert body == second.request().body()
    assert "channel_gains" not in body and len(body["links"]) >= 12
    assert body["params"]["bandwidth"] == 1e6 and body["params"]["noise_power"] == pytest.approx(10**-13.4)
    low, high = CellConfig().task_bits
    assert all(low <= user["task_size"] <= high for user in body["users"])
    assert body["params"]["p_max"] == 0.2


def test_uniform_scenario_is_dense_and_positive():
    body = uniform_scenario(6, 2, seed=0).body()
    gains = np.array(body["channel_gains"])
    assert gains.shape == (6, 2) and (gains > 0).all() and (gains <= 1).all()


class FakeService:
    """A scripted service: lognn is 30 % worse than local-search until a fine-tune succeeds;
    lognn-refine answers in 10 ms cold and 4 ms warm-started."""

    def __init__(self, job_polls_to_finish: int = 2, outcome: str = "succeeded") -> None:
        self.version, self.gap = "1", 0.30
        self.polls_left, self.outcome = job_polls_to_finish, outcome
        self.finetune_bodies: list[dict] = []
        self.solvers: list[str] = []
        self.bodies: list[dict] = []

    def __call__(self, request: httpx.Request) -> httpx.Response:
        if request.url.path == "/allocate":
            body = json.loads(request.content)
            self.solvers.append(body["solver"])
            self.bodies.append(body)
            reference = sum(user["task_size"] for user in body["users"]) / 1e6
            delay = reference * (1 + self.gap) if body["solver"] == "lognn" else reference
            inference_ms = 2.0
            if body["solver"] == "lognn-refine":
                inference_ms = 4.0 if "warm_start" in body else 10.0
            return httpx.Response(
                200,
                json={
                    "model_version": self.version,
                    "solver": body["solver"],
                    "allocations": [
                        {
                            "user": user["id"],
                            "server": body["servers"][0]["id"],
                            "offload": 1.0,
                            "power": 0.1,
                            "cpu": 1.0,
                        }
                        for user in body["users"]
                    ],
                    "users": [],
                    "unserved": [],
                    "predicted_delay": {"mean": delay, "total": delay, "max": delay, "served": len(body["users"])},
                    "inference_ms": inference_ms,
                },
            )
        if request.url.path == "/models/active":
            return httpx.Response(200, json={"version": self.version, "active": True})
        if request.url.path == "/finetune":
            self.finetune_bodies.append(json.loads(request.content))
            return httpx.Response(202, json={"job_id": "j1", "status_url": "/finetune/j1"})
        self.polls_left -= 1
        status = "running" if self.polls_left > 0 else self.outcome
        if status == "succeeded" and self.version == "1":
            self.version, self.gap = "2", 0.02
        return httpx.Response(
            200,
            json={
                "job_id": "j1",
                "status": status,
                "progress": {"step": 1, "total": 2},
                "loss": [1.0],
                "validation": {"active": 1.3, "candidate": 1.02},
                "model_version": "2" if status == "succeeded" else None,
            },
        )


def run_controller(service: FakeService, **options) -> tuple:
    client = LognnClient(
        http_client=httpx.Client(transport=httpx.MockTransport(service), base_url="http://fake"), sleep=lambda s: None
    )
    config = ControllerConfig(
        **{
            "steps": 12,
            "compare_every": 1,
            "gap_window": 2,
            "cooldown": 2,
            "finetune_steps": 7,
            "poll_interval_s": 0.0,
            "min_finetune_cells": 2,
            "finetune_cells": 4,
            "wait_for_finetune": False,
            **options,
        }
    )
    return EdgeController(client, MecCell(9, 3, seed=2), config).run(), client


def test_controller_fine_tunes_when_the_gap_grows_and_picks_up_the_new_version():
    service = FakeService()
    result, _ = run_controller(service)
    [body] = service.finetune_bodies
    assert body["use_recent_traffic"] is False and body["steps"] == 7
    # The last cells the controller saw (slots 0 and 1), as /allocate bodies.
    lognn = [cell for cell in service.bodies if cell["solver"] == "lognn"]
    assert len(body["scenarios"]) == 2 and body["scenarios"][1]["users"] == lognn[1]["users"]
    [event] = result.finetunes
    # Two compared slots (0 and 1) fill the window; the job starts at slot 1 and finishes two polls later.
    assert (event.start_slot, event.end_slot, event.status, event.model_version) == (1, 3, "succeeded", "2")
    assert event.reason.startswith("gap 30.0%")
    assert [r.model_version for r in result.records[:4]] == ["1", "1", "1", "1"]
    assert {r.model_version for r in result.records[4:]} == {"2"}
    assert all(r.gap == pytest.approx(0.02) for r in result.records[4:])
    assert "started" in result.records[1].event and "succeeded" in result.records[3].event
    assert result.gap_by_version() == {"1": pytest.approx(0.30), "2": pytest.approx(0.02)}
    assert result.summary()["mean_gap_by_version"] == result.gap_by_version()


def test_the_reference_is_asked_with_its_own_budget_and_lognn_with_none():
    service = FakeService()
    run_controller(service, steps=2, reference_budget_ms=1234.0, compare_refine=False)
    budgets = {cell["solver"]: cell.get("time_budget_ms") for cell in service.bodies}
    assert budgets == {"lognn": None, "local-search": 1234.0}


def test_a_reference_budget_out_of_the_service_range_is_refused():
    with pytest.raises(ValueError, match="reference_budget_ms"):
        ControllerConfig(reference_budget_ms=0.0)


def test_the_gap_is_reported_before_the_shift_after_it_and_after_the_publish():
    result, _ = run_controller(FakeService(), shift_at=1)
    assert result.phases() == [("before the shift", 0, 1), ("after the shift", 1, 4), ("after the publish", 4, 12)]
    assert result.gap_by_phase() == {
        "before the shift": pytest.approx(0.30),
        "after the shift": pytest.approx(0.30),
        "after the publish": pytest.approx(0.02),
    }
    assert result.summary()["mean_gap_by_phase"] == result.gap_by_phase()
    nothing_published, _ = run_controller(FakeService(outcome="rejected"), shift_at=6)
    assert [name for name, _, _ in nothing_published.phases()] == ["before the shift", "after the shift"]


def test_by_default_the_controller_waits_for_its_fine_tune_and_keeps_going():
    service = FakeService(job_polls_to_finish=3)
    result, _ = run_controller(service, wait_for_finetune=True)
    [event] = result.finetunes
    assert event.start_slot == event.end_slot == 1 and event.status == "succeeded"
    assert {r.model_version for r in result.records[2:]} == {"2"}
    assert len(result.records) == 12


def test_a_fine_tune_waits_for_enough_cells():
    service = FakeService()
    result, _ = run_controller(service, min_finetune_cells=4, finetune_cells=4)
    [event] = result.finetunes
    assert event.start_slot == 3 and len(service.finetune_bodies[0]["scenarios"]) == 4


def test_every_slot_sends_the_previous_association_as_warm_start():
    service = FakeService()
    run_controller(service, compare_every=0, max_finetunes=0)
    lognn = [body for body in service.bodies if body["solver"] == "lognn"]
    assert "warm_start" not in lognn[0]
    first_server = lognn[0]["servers"][0]["id"]
    assert lognn[1]["warm_start"] == [{"user": user["id"], "server": first_server} for user in lognn[0]["users"]]
    service = FakeService()
    run_controller(service, compare_every=0, max_finetunes=0, warm_start=False)
    assert not any("warm_start" in body for body in service.bodies)


def test_compared_slots_time_lognn_refine_cold_and_warm():
    service = FakeService()
    result, _ = run_controller(service, compare_every=2, max_finetunes=0)
    timed = [r for r in result.records if not math.isnan(r.refine_cold_ms)]
    assert [r.slot for r in timed] == [2, 4, 6, 8, 10]  # slot 0 has no previous association
    figures = result.summary()["warm_start"]
    assert figures["median_time_ratio"] == pytest.approx(0.4) and figures["warm_no_worse"] == 1.0
    assert figures["slots"] == 5


def test_controller_honours_the_fine_tune_budget_and_schedule():
    service = FakeService(job_polls_to_finish=1, outcome="rejected")
    result, _ = run_controller(service, compare_every=0, finetune_every=3, max_finetunes=2)
    assert [e.status for e in result.finetunes] == ["rejected", "rejected"]
    assert [e.reason for e in result.finetunes] == ["schedule", "schedule"]
    assert set(service.solvers) == {"lognn"}


def test_controller_waits_for_a_job_running_at_the_end():
    service = FakeService(job_polls_to_finish=50)
    result, _ = run_controller(service, steps=3)
    [event] = result.finetunes
    assert event.status == "succeeded" and event.end_slot == 2
    assert "succeeded" in result.records[-1].event and result.notes
    # The slots all ran on version 1; the summary reports the version active after the job.
    assert {r.model_version for r in result.records} == {"1"} and result.summary()["final_model_version"] == "2"


def test_controller_turns_comparison_off_when_the_reference_solver_is_unknown():
    service = FakeService()

    def refuse_local_search(request: httpx.Request) -> httpx.Response:
        if request.url.path == "/allocate" and json.loads(request.content)["solver"] == "local-search":
            return httpx.Response(
                422, json={"error": {"code": "invalid_input", "message": "unknown solver", "details": []}}
            )
        return service(request)

    client = LognnClient(
        http_client=httpx.Client(transport=httpx.MockTransport(refuse_local_search), base_url="http://fake")
    )
    result = EdgeController(client, MecCell(5, 2, seed=0), ControllerConfig(steps=4, compare_every=1)).run()
    assert all(math.isnan(r.gap) for r in result.records) and not result.finetunes
    assert "comparison off" in result.notes[0]


def test_steps_are_bounded():
    with pytest.raises(ValueError):
        ControllerConfig(steps=0)
    with pytest.raises(ValueError):
        ControllerConfig(steps=10**9)


def test_csv_and_plot_are_written(tmp_path):
    result, _ = run_controller(FakeService(), steps=6)
    write_csv(result.records, tmp_path / "run.csv")
    plot(result, tmp_path / "run.png")
    rows = list(csv.DictReader((tmp_path / "run.csv").open()))
    assert [int(r["slot"]) for r in rows] == list(range(6))
    assert float(rows[0]["delay_mean"]) == pytest.approx(result.records[0].delay_mean)
    assert (tmp_path / "run.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize(
    "status, finetune_calls, note",
    [
        (409, 2, "retrying after the cooldown"),
        (422, 1, "fine-tuning off"),
    ],
)
def test_controller_survives_a_refused_fine_tune(status, finetune_calls, note):
    service, refusals = FakeService(), []

    def refuse_finetune(request: httpx.Request) -> httpx.Response:
        if request.url.path == "/finetune":
            refusals.append(request)
            return httpx.Response(status, json={"error": {"code": "x", "message": "refused", "details": []}})
        return service(request)

    client = LognnClient(
        http_client=httpx.Client(transport=httpx.MockTransport(refuse_finetune), base_url="http://fake")
    )
    config = ControllerConfig(steps=8, compare_every=0, finetune_every=2, cooldown=2, min_finetune_cells=2)
    result = EdgeController(client, MecCell(5, 2, seed=0), config).run()
    assert len(refusals) == finetune_calls and not result.finetunes and note in result.notes[0]
    assert len(result.records) == 8
