"""A fine-tune job's spec and gate from the settings (service/jobs/specs.py)."""

import pytest
import torch

from service.core.data import paper_scenario
from service.core.training import PublishGate
from service.infra.settings import Settings
from service.jobs import TooFewScenarios, finetune_spec, publish_gate


def cells(count: int, seed: int) -> list:
    generator = torch.Generator().manual_seed(seed)
    return [paper_scenario(4, 2, generator) for _ in range(count)]


def test_the_gate_and_the_job_budget_come_from_the_settings(tmp_path):
    settings = Settings(
        model_store=tmp_path,
        finetune_min_held_out=3,
        finetune_margin=0.05,
        finetune_reference_tolerance=0.1,
        finetune_threads=2,
        finetune_processes=3,
        finetune_niceness=5,
    )
    assert publish_gate(settings) == PublishGate(min_held_out=3, margin=0.05, tolerance=0.1)
    spec = finetune_spec(settings, "4", cells(12, 0), steps=7, learning_rate=0.01, seed=2)
    assert (spec.store_root, spec.base_version, spec.steps, spec.learning_rate, spec.seed) == (
        str(tmp_path),
        "4",
        7,
        0.01,
        2,
    )
    assert (spec.threads, spec.processes, spec.niceness, spec.gate) == (2, 3, 5, publish_gate(settings))


def test_body_cells_come_before_traffic_and_the_total_is_capped(tmp_path):
    settings = Settings(
        model_store=tmp_path, finetune_max_scenarios=5, finetune_holdout_fraction=0.4, finetune_min_held_out=2
    )
    body, traffic = cells(3, 0), cells(4, 1)
    spec = finetune_spec(
        settings, "1", body, traffic, {"traffic_replicas": {"a": 4}}, steps=1, learning_rate=0.1, seed=0
    )
    kept = {id(cell) for cell in spec.train + spec.held_out}
    assert kept == {id(cell) for cell in body + traffic[:2]}
    assert (len(spec.train), len(spec.held_out)) == (3, 2)
    assert spec.data == {
        "from_body": 3,
        "from_recent_traffic": 4,
        "train": 3,
        "held_out": 2,
        "traffic_replicas": {"a": 4},
    }


def test_fewer_than_two_cells_in_all_make_no_job(tmp_path):
    with pytest.raises(TooFewScenarios, match=r"at least 2 scenarios, got 1 \(0 in the body, 1 from recent traffic\)"):
        finetune_spec(Settings(model_store=tmp_path), "1", [], cells(1, 0), steps=1, learning_rate=0.1, seed=0)


def test_a_held_out_part_under_the_gates_minimum_makes_no_job_and_says_what_would(tmp_path):
    settings = Settings(model_store=tmp_path, finetune_min_held_out=8, finetune_holdout_fraction=0.25)
    with pytest.raises(TooFewScenarios) as refused:
        finetune_spec(settings, "1", cells(6, 0), cells(10, 1), steps=1, learning_rate=0.1, seed=0)
    message = str(refused.value)
    assert "needs at least 8 held-out scenarios" in message and "would hold out 4 of 16" in message
    assert "(6 in the body, 10 from recent traffic" in message and "send at least 30 scenarios" in message
    spec = finetune_spec(settings, "1", cells(30, 0), steps=1, learning_rate=0.1, seed=0)
    assert len(spec.held_out) == 8


def test_a_minimum_no_request_can_reach_is_said_so(tmp_path):
    settings = Settings(model_store=tmp_path, finetune_min_held_out=8, finetune_max_scenarios=20)
    with pytest.raises(TooFewScenarios, match="no request of at most 20 scenarios can"):
        finetune_spec(settings, "1", cells(20, 0), steps=1, learning_rate=0.1, seed=0)
