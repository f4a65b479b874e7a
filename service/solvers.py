"""The solver registry behind ``POST /allocate``'s ``solver`` field.

A solver maps one :class:`Scenario` (in the caller's units) to an exactly feasible
:class:`Allocation` of the same shape. Solvers live in their own modules and register
themselves with :func:`solver`; this module registers ``equal-split`` and ``lognn``, and
:func:`registry` imports every other module in ``SOLVER_MODULES``, so the registry is
complete whoever asks first.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import Callable

from service.allocator import allocate
from service.model import LOGNN
from service.problem import Allocation, Scenario


@dataclass(frozen=True)
class SolverContext:
    """What a solver may use besides the scenario: the active model, a seed, a time budget."""

    model: LOGNN | None = None
    seed: int = 0
    time_budget_s: float | None = None


SolveFn = Callable[[Scenario, SolverContext], Allocation]


@dataclass(frozen=True)
class SolverSpec:
    name: str
    solve: SolveFn
    needs_model: bool
    description: str


SOLVER_MODULES = (
    "service.baselines.local_search",
    "service.baselines.refine",
    "service.baselines.ga",
)

_REGISTRY: dict[str, SolverSpec] = {}


def solver(name: str, *, needs_model: bool = False, description: str = "") -> Callable[[SolveFn], SolveFn]:
    """Decorator registering ``fn`` under ``name``."""
    def decorate(fn: SolveFn) -> SolveFn:
        _REGISTRY[name] = SolverSpec(name, fn, needs_model, description or (fn.__doc__ or "").strip())
        return fn
    return decorate


def registry() -> dict[str, SolverSpec]:
    for module in SOLVER_MODULES:
        importlib.import_module(module)
    return dict(_REGISTRY)


def get_solver(name: str) -> SolverSpec:
    solvers = registry()
    if name not in solvers:
        raise KeyError(f"unknown solver {name!r}; known: {', '.join(sorted(solvers))}")
    return solvers[name]


def equal_split_allocation(scenario: Scenario) -> Allocation:
    """Every user splits task and power equally over its links; every server splits its CPU
    equally over its links."""
    present = (scenario.gain > 0).to(scenario.gain.dtype)
    user_links = present.sum(-1, keepdim=True).clamp(min=1)
    server_links = present.sum(0, keepdim=True).clamp(min=1)
    offload = present / user_links
    power = present * scenario.params.p_max / user_links
    cpu = present * scenario.cpu.unsqueeze(0) / server_links
    return Allocation(offload, power, cpu)


@solver("equal-split", description="equal offload, power and CPU over every link (a naive baseline)")
def _equal_split(scenario: Scenario, context: SolverContext) -> Allocation:
    return equal_split_allocation(scenario)


@solver("lognn", needs_model=True, description="one LOGNN forward pass plus feasible post-processing")
def _lognn(scenario: Scenario, context: SolverContext) -> Allocation:
    if context.model is None:
        raise RuntimeError("the lognn solver needs a loaded model")
    batch = scenario.as_batch()
    return allocate(context.model, batch).scenario(batch, 0)
