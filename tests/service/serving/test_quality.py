"""The quality sampler's reference answer."""

import torch

from service.core.data import FAMILIES
from service.serving import quality


def test_the_reference_gets_its_own_budget_rather_than_the_solvers_short_default(monkeypatch):
    asked = []
    solver = quality.get_solver(quality.REFERENCE_SOLVER)

    class Recording:
        def solve(self, request):
            asked.append(request.time_budget_s)
            return solver.solve(request)

    monkeypatch.setattr(quality, "get_solver", lambda name: Recording())
    scenario = FAMILIES["paper"](torch.Generator().manual_seed(0), num_servers=2, num_users=6)
    quality._reference_answer(scenario)
    assert asked == [quality.REFERENCE_BUDGET_S]
