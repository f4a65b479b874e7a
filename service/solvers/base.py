"""What every solver is: a function from one solve request (and the model, for model solvers) to
a feasible allocation; and the request itself, the one carrier from the API to every solver."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import torch

from service.core.postprocess import Scorer
from service.core.problem import Allocation, Scenario
from service.core.problem.arrays import scenario_arrays, scenario_from_arrays


@dataclass(frozen=True)
class SolveRequest:
    """One solve: the scenario and what the request asks of it.

    ``solver``: the solver's name; ``model_version``: the model version that answers (None: the
    serving one); ``time_budget_s``: the wall time an iterative solver may spend (None: its own
    default); ``warm_start``: the previous slot's association, [N] server index per user, -1
    for local, -2 for no hint (iterative solvers start from it and never end worse than it);
    ``seed``. The model is never part of it: the caller hands it over, or a solver process
    loads ``model_version`` itself. It pickles as plain arrays (:meth:`__reduce__`).
    """

    scenario: Scenario
    solver: str = "lognn"
    model_version: str | None = None
    time_budget_s: float | None = None
    warm_start: torch.Tensor | None = None
    seed: int = 0

    def __reduce__(self) -> tuple[Any, tuple]:
        # numpy views pickle by value; tensors would go to a solver process through torch's
        # shared-memory reductions, which move the request's storage into shared memory.
        arrays = {name: value.numpy() for name, value in scenario_arrays(self.scenario).items()}
        warm = None if self.warm_start is None else self.warm_start.numpy()
        return _unpickled, (arrays, self.solver, self.model_version, self.time_budget_s, warm, self.seed)


def _unpickled(
    arrays: dict[str, np.ndarray],
    solver: str,
    model_version: str | None,
    time_budget_s: float | None,
    warm: np.ndarray | None,
    seed: int,
) -> SolveRequest:
    """A pickled request rebuilt; its scenario was checked where the request was made."""
    scenario = scenario_from_arrays(arrays, check=False)
    warm_start = None if warm is None else torch.from_numpy(warm)
    return SolveRequest(scenario, solver, model_version, time_budget_s, warm_start, seed)


@dataclass(frozen=True)
class SolverAnswer:
    """A solver's feasible allocation, and for ``lognn`` which candidate won (``pipeline``)."""

    allocation: Allocation
    pipeline: str | None = None


class SolveFn(Protocol):
    def __call__(self, request: SolveRequest, model: Scorer | None = None) -> SolverAnswer: ...


@dataclass(frozen=True)
class SolverSpec:
    """A named solver: ``solve`` maps a request's scenario in the caller's units to an exactly
    feasible allocation of the same shape. ``iterative`` solvers honour time budgets and warm
    starts. ``normalises``: it maps the cell to canonical units itself (``problem.normalise``),
    so it raises ``NumericalRangeError`` for a cell float64 cannot represent; the solve service
    checks the cell first for the others, so every solver refuses the same cells."""

    name: str
    solve: SolveFn
    needs_model: bool
    description: str
    iterative: bool = False
    normalises: bool = False
    # Loads what the solver's first call would otherwise load inside its time budget (compiled
    # kernels); the solver pools run it once per process or thread, before any request.
    prepare: Callable[[], None] | None = None


def require_model(model: Scorer | None, name: str) -> Scorer:
    """The model, or a clear error for a model solver called without one."""
    if model is None:
        raise RuntimeError(f"the {name} solver needs a loaded model")
    return model
