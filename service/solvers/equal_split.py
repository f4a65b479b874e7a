"""``equal-split``: a naive baseline that spreads everything evenly."""

from __future__ import annotations

from service.core.problem import Allocation, Scenario

from .base import SolverContext, SolverSpec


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


def _solve(scenario: Scenario, context: SolverContext) -> Allocation:
    return equal_split_allocation(scenario)


SPEC = SolverSpec(
    "equal-split",
    _solve,
    needs_model=False,
    description="equal offload, power and CPU over every link (a naive baseline)",
)
