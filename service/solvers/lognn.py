"""``lognn``: one LOGNN forward pass plus the default exact post-processing pipeline."""

from __future__ import annotations

from service.core.problem import Allocation, Scenario

from .base import SolverContext, SolverSpec, require_model


def _solve(scenario: Scenario, context: SolverContext) -> Allocation:
    from service.core.postprocess import allocate  # the model stack loads only when this solver runs

    batch = scenario.as_batch()
    return allocate(require_model(context, "lognn"), batch).scenario(batch, 0)


SPEC = SolverSpec("lognn", _solve, needs_model=True, description="one LOGNN forward pass plus feasible post-processing")
