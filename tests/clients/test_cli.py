"""The client commands of ``lognn``, each against a scripted MockTransport service."""

from __future__ import annotations

import argparse
import json

import httpx
import pytest

from clients import LognnClient, cli
from clients.models import AllocateResponse

ANSWER = {
    "model_version": "1",
    "solver": "lognn",
    "allocations": [
        {"user": "u1", "server": "s1", "offload": 1.0, "power": 1.0, "cpu": 0.5},
        {"user": "u2", "server": "s1", "offload": 0.25, "power": 0.5, "cpu": 0.1},
        {"user": "u2", "server": "s2", "offload": 0.75, "power": 0.5, "cpu": 0.9},
    ],
    "users": [
        {"id": "u1", "delay": 2.5, "transmission_delay": 0.5, "computing_delay": 2.0},
        {"id": "u2", "delay": 1.5, "transmission_delay": 0.5, "computing_delay": 1.0},
    ],
    "predicted_delay": {"mean": 2.0, "total": 4.0, "max": 2.5},
    "inference_ms": 1.25,
}


GATE_DECISIONS = {"succeeded": "accepted", "rejected": "rejected"}


def job(status: str, step: int) -> dict:
    return {
        "job_id": "j7",
        "status": status,
        "progress": {"step": step, "total": 3},
        "loss": [0.9, 0.8][:step],
        "validation": {
            "active": 2.0,
            "candidate": 1.5,
            "decision": GATE_DECISIONS.get(status),
            "reason": "held-out x0.75",
        }
        if step == 3
        else {},
        "model_version": "2" if status == "succeeded" else None,
    }


class Service:
    def __init__(self, outcome: str = "succeeded", ready: bool = True) -> None:
        self.outcome, self.is_ready = outcome, ready
        self.requests: list[httpx.Request] = []
        self.polls = 0

    def __call__(self, request: httpx.Request) -> httpx.Response:
        self.requests.append(request)
        path = request.url.path
        if path == "/allocate":
            body = json.loads(request.content)
            if any(user["task_size"] <= 0 for user in body["users"]):
                return httpx.Response(
                    422,
                    json={
                        "error": {
                            "code": "invalid_input",
                            "message": "task_size must be > 0",
                            "details": [{"field": "users[0].task_size", "message": "must be > 0"}],
                        }
                    },
                )
            return httpx.Response(200, json=ANSWER)
        if path == "/allocate/batch":
            cells = json.loads(request.content)["cells"]
            refused = {"error": {"code": "invalid_input", "message": "cells[1].users is empty", "details": []}}
            return httpx.Response(200, json={"results": [ANSWER if cell["users"] else refused for cell in cells]})
        if path == "/finetune":
            return httpx.Response(202, json={"job_id": "j7", "status_url": "/finetune/j7"})
        if path.startswith("/finetune/"):
            self.polls += 1
            return httpx.Response(200, json=job("running" if self.polls < 3 else self.outcome, min(self.polls, 3)))
        if path == "/models":
            return httpx.Response(
                200,
                json={
                    "active": "2",
                    "serving": "2",
                    "versions": [
                        {
                            "version": "1",
                            "active": False,
                            "good": True,
                            "lineage": ["1"],
                            "metrics": {"mean_delay": 1.7},
                        },
                        {
                            "version": "2",
                            "active": True,
                            "good": True,
                            "parent": "1",
                            "lineage": ["2", "1"],
                            "created_at": "2026-12-13T01:00:00Z",
                            "metrics": {
                                "held_out_mean_delay": 1.5,
                                "gate": {
                                    "reference": {
                                        "paper": {"active": 2.5, "candidate": 2.25, "change": 0.9},
                                        "rural": {"active": 7.0, "candidate": 7.5, "change": 1.07},
                                    }
                                },
                            },
                        },
                    ],
                },
            )
        if path == "/models/active":
            return httpx.Response(200, json={"version": "2" if self.polls >= 3 else "1", "active": True})
        if path == "/models/1/activate":
            return httpx.Response(200, json={"version": "1", "active": True})
        if path == "/models/9/activate":
            return httpx.Response(404, json={"error": {"code": "not_found", "message": "no version 9", "details": []}})
        if path == "/healthz":
            return httpx.Response(200, json={"status": "ok"})
        if path == "/readyz":
            if self.is_ready:
                return httpx.Response(200, json={"status": "ready", "model_version": "2"})
            return httpx.Response(503, json={"status": "loading", "detail": "warming up"})
        return httpx.Response(404, json={"error": {"code": "not_found", "message": path, "details": []}})


@pytest.fixture
def service(monkeypatch) -> Service:
    fake = Service()

    def make_client(args: argparse.Namespace) -> LognnClient:
        client = LognnClient(
            http_client=httpx.Client(transport=httpx.MockTransport(fake), base_url="http://fake"),
            token=args.token,
            admin_token=args.admin_token,
            sleep=lambda seconds: None,
        )
        return client

    monkeypatch.setattr(cli, "make_client", make_client)
    return fake


def run(*argv: str) -> int:
    parser = argparse.ArgumentParser(prog="lognn")
    cli.register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return args.handler(args)


def test_allocate_generated_scenario_prints_a_table(service, capsys):
    assert run("allocate", "--users", "6", "--servers", "2", "--seed", "4") == 0
    sent = json.loads(service.requests[0].content)
    assert len(sent["users"]) == 6 and len(sent["channel_gains"][0]) == 2
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].split()[:4] == ["user", "delay", "transmission", "computing"]
    assert lines[2].split()[:4] == ["u2", "1.5", "0.5", "1"]
    assert "s1(0.25) p=0.5 f=0.1, s2(0.75) p=0.5 f=0.9" in lines[2]
    assert lines[-1] == ("solver lognn, model version 1, inference 1.25 ms; delay mean 2, total 4, max 2.5")


def test_allocate_from_file_with_json_output(service, tmp_path, capsys):
    body = {"users": [{"id": "a", "task_size": 1.0}], "servers": [{"id": "b", "cpu": 2.0}], "channel_gains": [[0.5]]}
    path = tmp_path / "request.json"
    path.write_text(json.dumps(body))
    assert run("allocate", "--input", str(path), "--solver", "local-search", "--json", "--token", "t") == 0
    assert json.loads(service.requests[0].content) == {**body, "solver": "local-search"}
    assert service.requests[0].headers["Authorization"] == "Bearer t"
    assert json.loads(capsys.readouterr().out)["predicted_delay"]["mean"] == 2.0


def test_allocate_sends_pinning_budget_and_warm_start(service, tmp_path, capsys):
    warm = tmp_path / "warm.json"
    warm.write_text(json.dumps({"u1": "s2", "u2": None}))
    args = ("allocate", "--users", "6", "--model-version", "3", "--time-budget-ms", "25", "--warm-start", str(warm))
    assert run(*args) == 0
    sent = json.loads(service.requests[0].content)
    assert sent["model_version"] == "3" and sent["time_budget_ms"] == 25.0
    assert sent["warm_start"] == [{"user": "u1", "server": "s2"}, {"user": "u2", "server": None}]


def test_allocate_batch_prints_one_line_per_cell_and_fails_on_a_refused_one(service, tmp_path, capsys):
    body = {"users": [{"id": "a", "task_size": 1.0}], "servers": [{"id": "b", "cpu": 2.0}], "channel_gains": [[0.5]]}
    path = tmp_path / "cells.json"
    path.write_text(json.dumps([body, {**body, "users": []}]))
    assert run("allocate", "--batch", str(path), "--solver", "local-search") == 1
    sent = json.loads(service.requests[0].content)
    assert service.requests[0].url.path == "/allocate/batch" and len(sent["cells"]) == 2
    assert all(cell["solver"] == "local-search" for cell in sent["cells"])
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("cell 0: solver lognn, version 1") and "delay mean 2" in lines[0]
    assert lines[1] == "cell 1: error invalid_input: cells[1].users is empty"
    path.write_text(json.dumps({"cells": [body]}))
    assert run("allocate", "--batch", str(path), "--json") == 0
    assert json.loads(capsys.readouterr().out)["results"][0]["solver"] == "lognn"


def test_allocation_table_shows_local_shares_and_unserved_users():
    answer = AllocateResponse.model_validate(
        {
            **ANSWER,
            "allocations": [{"user": "u1", "server": None, "offload": 1.0, "power": 0.0, "cpu": 0.3}],
            "users": ANSWER["users"][:1],
            "unserved": ["u9"],
        }
    )
    lines = cli.allocation_table(answer).splitlines()
    assert "local(1.00) p=0 f=0.3" in lines[1]
    assert lines[-1] == "unserved (no link, no local CPU): u9"


def test_allocate_from_the_cell_uses_sparse_links(service):
    assert run("allocate", "--users", "9", "--cell") == 0
    sent = json.loads(service.requests[0].content)
    assert "links" in sent and len(sent["servers"]) == 3


def test_allocate_reports_the_service_refusal(service, tmp_path, capsys):
    path = tmp_path / "bad.json"
    path.write_text(
        json.dumps(
            {"users": [{"id": "a", "task_size": -1.0}], "servers": [{"id": "b", "cpu": 1.0}], "channel_gains": [[0.5]]}
        )
    )
    assert run("allocate", "--input", str(path)) == 1
    error = capsys.readouterr().err
    assert "HTTP 422 invalid_input: task_size must be > 0" in error and "users[0].task_size" in error


def test_allocate_unreadable_input_is_exit_2(service, tmp_path):
    path = tmp_path / "broken.json"
    path.write_text("{not json")
    assert run("allocate", "--input", str(path)) == 2
    assert service.requests == []


@pytest.mark.parametrize(
    "body, problem",
    [
        ({"users": [{"id": "a", "task_sise": 1.0}], "servers": [{"id": "b", "cpu": 1.0}], "links": []}, "task_sise"),
        ({"users": [{"id": "a", "task_size": 1.0}], "servers": [{"id": "b", "cpu": 1.0}]}, "one of channel_gains"),
    ],
)
def test_allocate_refuses_a_typo_or_a_cell_without_links_before_sending(service, tmp_path, capsys, body, problem):
    path = tmp_path / "request.json"
    path.write_text(json.dumps(body))
    assert run("allocate", "--input", str(path)) == 2
    assert problem in capsys.readouterr().err and service.requests == []


@pytest.mark.parametrize("outcome, code", [("succeeded", 0), ("rejected", 0), ("failed", 1)])
def test_finetune_follows_the_job_and_shows_validation(service, capsys, outcome, code):
    service.outcome = outcome
    assert run("finetune", "--steps", "3", "--poll-interval", "0", "--admin-token", "adm") == code
    sent = service.requests[0]
    assert json.loads(sent.content) == {"steps": 3} and sent.headers["Authorization"] == "Bearer adm"
    captured = capsys.readouterr()
    assert f"job j7: {outcome}" in captured.out
    assert "held-out mean delay: active 2, candidate 1.5 (-25.00%)" in captured.out
    if outcome in GATE_DECISIONS:
        assert f"publish gate: {GATE_DECISIONS[outcome]}: held-out x0.75" in captured.out
    assert "3/3" in captured.err  # the tqdm bar reached the job's total


def test_finetune_no_wait_prints_the_job_id(service, capsys):
    assert run("finetune", "--no-wait", "--no-recent-traffic") == 0
    assert json.loads(service.requests[0].content) == {"use_recent_traffic": False}
    assert capsys.readouterr().out.strip() == "j7"


def test_models_lists_lineage_and_reference_set_figures_and_activates(service, capsys):
    assert run("models") == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].split() == ["version", "lineage", "created", "paper", "rural"]
    # Version 1 has no gate of its own: its figures are its child's "active" side, on the same cells.
    assert lines[1].split() == ["1", "1", "-", "2.5", "7"]
    assert lines[2].split() == ["*", "2", "2", "<-", "1", "2026-12-13T01:00:00Z", "2.25", "7.5"]
    assert "fixed reference set" in lines[3]
    assert run("models", "--activate", "1") == 0
    assert capsys.readouterr().out.strip() == "active version is now 1"
    assert run("models", "--activate", "9") == 1


def test_health_exit_code_follows_readiness(service, capsys):
    assert run("health") == 0
    assert "readyz: ok (HTTP 200, ready, model version 2)" in capsys.readouterr().out
    service.is_ready = False
    assert run("health", "--json") == 1
    assert json.loads(capsys.readouterr().out)["readyz"]["status_code"] == 503


def test_simulate_writes_csv_and_plot(service, tmp_path, capsys):
    assert (
        run(
            "simulate",
            "--steps",
            "4",
            "--users",
            "6",
            "--servers",
            "2",
            "--compare-every",
            "0",
            "--finetune-every",
            "2",
            "--min-finetune-cells",
            "2",
            "--final-wait",
            "5",
            "--out",
            str(tmp_path),
        )
        == 0
    )
    out = capsys.readouterr().out
    assert "finetune j7 started (schedule, 3 cells)" in out and "finetune j7 succeeded -> version 2" in out
    assert "# mean gap of model version" not in out  # nothing compared
    assert '"final_model_version": "2"' in out
    assert len((tmp_path / "simulation.csv").read_text().splitlines()) == 5
    assert (tmp_path / "simulation.png").stat().st_size > 0


def test_simulate_steps_are_bounded(service):
    with pytest.raises(SystemExit):
        run("simulate", "--steps", "0")
