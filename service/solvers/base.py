"""What every solver is: a function from one scenario (and a context) to a feasible allocation."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch

from service.core.model import LOGNN
from service.core.problem import Allocation, Scenario


@dataclass(frozen=True)
class SolverContext:
    """What a solver may use besides the scenario.

    ``model``: the model answering (model solvers only); ``seed``; ``time_budget_s``: the
    wall time an iterative solver may spend (None: its own default); ``warm_start``: the
    previous slot's association, [N] server index per user, -1 for local, -2 for no hint
    (iterative solvers start from it and never end worse than it).
    """

    model: LOGNN | None = None
    seed: int = 0
    time_budget_s: float | None = None
    warm_start: torch.Tensor | None = None


@dataclass(frozen=True)
class SolverAnswer:
    """A solver's feasible allocation, and for ``lognn`` which candidate won (``pipeline``)."""

    allocation: Allocation
    pipeline: str | None = None


SolveFn = Callable[[Scenario, SolverContext], SolverAnswer]


@dataclass(frozen=True)
class SolverSpec:
    """A named solver: ``solve`` maps a scenario in the caller's units to an exactly feasible
    allocation of the same shape. ``iterative`` solvers honour time budgets and warm starts.
    ``normalises``: it maps the cell to canonical units itself (``problem.normalise``), so it
    raises ``NumericalRangeError`` for a cell float64 cannot represent; the runtime checks
    the cell first for the others, so every solver refuses the same cells."""

    name: str
    solve: SolveFn
    needs_model: bool
    description: str
    iterative: bool = False
    normalises: bool = False


def require_model(context: SolverContext, name: str) -> LOGNN:
    """The context's model, or a clear error for a model solver called without one."""
    if context.model is None:
        raise RuntimeError(f"the {name} solver needs a loaded model")
    return context.model
