"""What every solver is: a function from one scenario (and a context) to a feasible allocation."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

from service.core.problem import Allocation, Scenario

if TYPE_CHECKING:  # the model stack is imported only by the solvers that run it
    from service.core.model import LOGNN


@dataclass(frozen=True)
class SolverContext:
    """What a solver may use besides the scenario: the active model, a seed, a time budget,
    and a warm start: the previous slot's association, per user a server index, -1 for its
    own CPU or None for no preference (see :func:`service.solvers.local_search.choice_from_servers`;
    iterative solvers start from it and never end worse than it)."""

    model: LOGNN | None = None
    seed: int = 0
    time_budget_s: float | None = None
    warm_start: tuple[int | None, ...] | None = None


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
