import copy
import math

import pytest
import torch

from service.core.data import FAMILIES, reference_set
from service.core.model import LOGNN, LOGNNConfig
from service.core.training import PublishGate, TrainConfig, fine_tune, fine_tune_config, fit, judge, validation_metrics
from service.core.training.finetune import gate_decision, geometric_change

GATE = PublishGate(min_held_out=2, margin=0.01, tolerance=0.02)


def tiny_model(seed: int = 0) -> LOGNN:
    torch.manual_seed(seed)
    return LOGNN(LOGNNConfig(hidden=16, head_hidden=8))


def cells(family: str, count: int, seed: int) -> list:
    generator = torch.Generator().manual_seed(seed)
    return [FAMILIES[family](generator, num_servers=3) for _ in range(count)]


def test_a_tie_is_refused_and_the_reason_says_so():
    base = tiny_model()
    report = judge(base, copy.deepcopy(base), cells("pathloss", 3, 1), {"paper": cells("paper", 2, 2)}, GATE)
    assert not report.accepted
    assert report.change == pytest.approx(1.0)
    assert "not better by the margin" in report.reason
    assert report.reference["paper"]["change"] == pytest.approx(1.0)


def test_too_few_held_out_scenarios_are_refused_before_training():
    base = tiny_model()
    config = fine_tune_config(steps=5, learning_rate=1e-3, seed=0, threads=1, train_count=4)
    outcome = fine_tune(base, cells("paper", 4, 3), cells("paper", 1, 4), config, gate=GATE)
    assert not outcome.accepted and outcome.best_step is None
    assert outcome.report.reason == "1 held-out scenario, the gate needs at least 2"
    record = outcome.report.as_record()
    assert record["decision"] == "rejected" and record["active"] is None  # JSON has no NaN


def test_a_candidate_that_regresses_on_a_reference_family_is_refused_naming_it():
    better_here = 0.9
    reference = {"paper": {"change": 1.001}, "hotspots": {"change": 1.05}, "sparse": {"change": 0.8}}
    reason, accepted = gate_decision(better_here, reference, GATE)
    assert not accepted
    assert reason == "regresses on the reference set beyond x1.0200: hotspots x1.0500"
    reason, accepted = gate_decision(better_here, {"paper": {"change": 1.001}}, GATE)
    assert accepted and "x0.9000" in reason


def test_margins_and_infinities_decide_as_documented():
    assert gate_decision(0.995, {}, GATE) == (
        "not better by the margin: held-out delay x0.9950 of the base's, the gate needs x0.9900 or less",
        False,
    )
    assert not gate_decision(math.inf, {}, GATE)[1]
    assert geometric_change([2.0, 0.5], [1.0, 1.0]) == pytest.approx(1.0)
    assert geometric_change([1.0, math.inf], [1.0, 1.0]) == math.inf


def test_a_short_fine_tune_on_a_shifted_family_lowers_its_held_out_loss():
    paper_only = TrainConfig(
        steps=60, learning_rate=3e-3, eval_every=60, target_links=300, held_out=1, families={"paper": 1.0}
    )
    base = tiny_model(1)
    fit(base, paper_only.mixture(), paper_only)
    shifted_train, shifted_held_out = cells("pathloss", 24, 5), cells("pathloss", 6, 6)
    config = fine_tune_config(steps=40, learning_rate=3e-3, seed=0, threads=1, train_count=len(shifted_train))
    before = validation_metrics(base, shifted_held_out, config)["loss"]
    outcome = fine_tune(
        base, shifted_train, shifted_held_out, config, reference={"paper": reference_set("paper", 2)}, gate=GATE
    )
    after = validation_metrics(outcome.candidate, shifted_held_out, config)["loss"]
    assert after < before
    assert outcome.report.held_out == 6 and set(outcome.report.reference) == {"paper"}
