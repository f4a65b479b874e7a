"""What every solver is: a function from one scenario (and a context) to a feasible allocation."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from service.core.model import LOGNN
from service.core.problem import Allocation, Scenario


@dataclass(frozen=True)
class SolverContext:
    """What a solver may use besides the scenario: the active model, a seed, a time budget."""

    model: LOGNN | None = None
    seed: int = 0
    time_budget_s: float | None = None


SolveFn = Callable[[Scenario, SolverContext], Allocation]


@dataclass(frozen=True)
class SolverSpec:
    """A named solver: ``solve`` maps a scenario in the caller's units to an exactly feasible
    allocation of the same shape."""

    name: str
    solve: SolveFn
    needs_model: bool
    description: str


def require_model(context: SolverContext, name: str) -> LOGNN:
    """The context's model, or a clear error for a model solver called without one."""
    if context.model is None:
        raise RuntimeError(f"the {name} solver needs a loaded model")
    return context.model
