import argparse
import math

import pytest

from benchmarks.quality import budget_seconds, family_row
from model_store import SHIPPED_ROOT
from service.infra.storage import open_store


@pytest.mark.parametrize("text, seconds", [("0.02", 0.02), ("1", 1.0), ("none", None), ("None", None)])
def test_a_budget_is_positive_seconds_or_none(text, seconds):
    assert budget_seconds(text) == seconds


@pytest.mark.parametrize("text", ["0", "-1", "nan"])
def test_a_budget_that_is_not_positive_is_refused(text):
    with pytest.raises(argparse.ArgumentTypeError):
        budget_seconds(text)


def test_refine_without_a_budget_is_never_worse_than_the_network_on_a_family_row():
    model = open_store(SHIPPED_ROOT).active().model.eval()
    row = family_row(model, "pathloss", count=2, seed=5, search_budget_s=1.0, refine_budget_s=None)
    assert row["cells"] == 2
    refine, network = row["lognn-refine"], row["lognn"]
    assert refine["infeasible"] == network["infeasible"] == 0
    assert math.isfinite(refine["mean_delay"])
    assert refine["mean_delay"] <= network["mean_delay"] * (1 + 1e-12)


def test_the_network_and_refine_score_links_with_the_services_inference_engine(monkeypatch):
    import benchmarks.quality as quality
    from service.core.compiled_forward import CompiledForward
    from service.core.data import reference_set

    scored: list[str] = []
    original = CompiledForward.scores

    def counting(self, canonical):
        scored.append("engine")
        return original(self, canonical)

    monkeypatch.setattr(CompiledForward, "scores", counting)
    model = open_store(SHIPPED_ROOT).active().model.eval()
    solvers = quality.family_solvers(model, search_budget_s=0.1, refine_budget_s=0.01)
    cell = reference_set("paper", 1, seed=5)[0]
    scored.clear()  # the engine's own warm-up
    solvers["lognn"](cell, 0)
    assert scored == ["engine"]
    solvers["lognn-refine"](cell, 0)
    assert len(scored) >= 2
