"""``equal-split``: a naive baseline that spreads everything evenly."""

from __future__ import annotations

import torch

from service.core.postprocess import Scorer
from service.core.problem import Allocation, Scenario

from .base import SolverAnswer, SolveRequest, SolverSpec


def equal_split_allocation(scenario: Scenario) -> Allocation:
    """Every user splits its task equally over its options (its links and, with a local CPU,
    its device) and its power equally over its links; every server splits its CPU equally
    over its links."""
    dtype = torch.float64
    ones = torch.ones(scenario.num_links, dtype=dtype)
    user_links = torch.zeros(scenario.num_users, dtype=dtype).index_add_(0, scenario.link_user, ones)
    server_links = torch.zeros(scenario.num_servers, dtype=dtype).index_add_(0, scenario.link_server, ones)
    has_local = (scenario.local_cpu > 0).to(dtype)
    options = user_links + has_local  # >= 1: every user has a link or a local CPU
    offload = 1.0 / options[scenario.link_user]
    power = scenario.params.p_max / user_links[scenario.link_user]
    cpu = scenario.cpu.to(dtype)[scenario.link_server] / server_links[scenario.link_server]
    return Allocation(offload, power, cpu, has_local / options)


def _solve(request: SolveRequest, model: Scorer | None = None) -> SolverAnswer:
    return SolverAnswer(equal_split_allocation(request.scenario))


SPEC = SolverSpec(
    "equal-split",
    _solve,
    needs_model=False,
    description="equal offload over every user's links and device, equal power and CPU over every link "
    "(a naive baseline)",
)
