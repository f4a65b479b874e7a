import copy
import math

import pytest
import torch

from service.core.data import FAMILIES, reference_set
from service.core.model import LOGNN, LOGNNConfig
from service.core.training import (
    DEFAULT_RECIPE,
    FineTuneRecipe,
    PublishGate,
    TrainConfig,
    WeightedCells,
    fine_tune,
    fine_tune_config,
    fit,
    judge,
    validation_metrics,
)
from service.core.training.finetune import gate_decision, geometric_change, training_batches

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
    config = fine_tune_config(seed=0, threads=1, train_count=4, recipe=FineTuneRecipe(steps=5))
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


def test_replayed_cells_carry_the_replay_ratio_of_the_loss():
    traffic = cells("pathloss", 5, 7)
    config = fine_tune_config(seed=0, threads=1, train_count=4, replay_families={"paper": 1.0})
    drawn = training_batches(traffic, config)(torch.Generator().manual_seed(0))
    assert isinstance(drawn, WeightedCells)
    replayed = [w for cell, w in zip(drawn.cells, drawn.weights, strict=True) if not any(cell is t for t in traffic)]
    assert sum(drawn.weights) == pytest.approx(1.0)
    assert replayed and sum(replayed) == pytest.approx(DEFAULT_RECIPE.replay_ratio)


def test_the_anchor_keeps_the_weights_near_where_training_started():
    def distance_after(anchor_weight: float) -> float:
        model = tiny_model(2)
        start = [p.detach().clone() for p in model.parameters()]
        config = TrainConfig(steps=15, learning_rate=1e-2, eval_every=15, anchor_weight=anchor_weight)
        fit(model, cells("pathloss", 8, 8), config)
        return sum(float(((p.detach() - s) ** 2).sum()) for p, s in zip(model.parameters(), start, strict=True))

    assert distance_after(10.0) < 0.5 * distance_after(0.0)


def test_training_stops_after_patience_evaluations_without_a_better_score():
    config = TrainConfig(steps=100, learning_rate=0.0, eval_every=5, patience=2)
    result = fit(tiny_model(), cells("paper", 4, 9), config, validation=cells("paper", 2, 10))
    assert [entry["step"] for entry in result.history] == [5, 10, 15]
    assert result.best_metrics["step"] == 5


def mixture_trained_base() -> tuple[LOGNN, dict[str, float]]:
    """A tiny model trained briefly on a two-family mixture: the base a fine-tune starts from."""
    families = {"paper": 1.0, "pathloss": 1.0}
    config = TrainConfig(steps=80, learning_rate=3e-3, eval_every=80, target_links=300, held_out=1, families=families)
    base = tiny_model(1)
    fit(base, config.mixture(), config)
    return base.eval(), families


def test_a_fine_tune_on_a_shifted_family_lowers_its_loss_and_keeps_the_reference_families():
    base, families = mixture_trained_base()
    shifted_train, shifted_held_out = cells("hetero_cpu", 24, 5), cells("hetero_cpu", 6, 6)
    recipe = FineTuneRecipe(steps=40, evaluations=4)
    config = fine_tune_config(seed=0, threads=1, train_count=24, recipe=recipe, replay_families=families)
    before = validation_metrics(base, shifted_held_out, config)["loss"]
    reference = {name: reference_set(name, 3) for name in families}
    outcome = fine_tune(base, shifted_train, shifted_held_out, config, reference=reference, gate=GATE)
    after = validation_metrics(outcome.candidate, shifted_held_out, config)["loss"]
    assert after < before
    assert outcome.report.held_out == 6 and set(outcome.report.reference) == set(families)
    for name, figures in outcome.report.reference.items():
        assert figures["change"] <= 1 + GATE.tolerance, (name, figures)
