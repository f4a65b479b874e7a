"""Feasibility: the check of every constraint, and the repair of any output into a feasible allocation."""

from __future__ import annotations

import torch

from .objective import DelayReport, evaluate, kkt_cpu_split, transmission_rates
from .types import Allocation, Batch, Scenario, best_link, one_hot_association, per_scenario


def feasibility_violations(scenario: Scenario, allocation: Allocation, tol: float = 1e-9) -> list[str]:
    """Every constraint of docs/MODEL.md that ``allocation`` breaks, as readable messages.

    An empty list means the allocation is feasible and its delay is finite.
    """
    return checked_report(scenario, allocation, tol)[1]


def checked_report(
    scenario: Scenario, allocation: Allocation, tol: float = 1e-9
) -> tuple[DelayReport | None, list[str]]:
    """The exact delay of ``allocation`` and every constraint it breaks, from one evaluation.

    The report is None only when the allocation's shapes do not match the scenario's.
    """
    shape = tuple(scenario.gain.shape)
    for name, tensor in (("offload", allocation.offload), ("power", allocation.power), ("cpu", allocation.cpu_share)):
        if tuple(tensor.shape) != shape:
            return None, [f"{name} has shape {tuple(tensor.shape)}, expected {shape}"]
    report = evaluate(scenario, allocation)
    problems = _constraint_violations(scenario, allocation, tol)
    problems += [
        f"user {i} has infinite delay (offload on a link with zero rate or cpu)"
        for i in torch.nonzero(~torch.isfinite(report.per_user)).flatten().tolist()
    ]
    return report, problems


def _constraint_violations(scenario: Scenario, allocation: Allocation, tol: float) -> list[str]:
    problems: list[str] = []
    present = scenario.gain > 0
    tensors = {"offload": allocation.offload, "power": allocation.power, "cpu": allocation.cpu_share}
    for name, tensor in tensors.items():
        if not torch.isfinite(tensor).all():
            problems.append(f"{name} has non-finite values")
        if (tensor < 0).any():
            problems.append(f"{name} has negative values")
        if (tensor[~present] != 0).any():
            problems.append(f"{name} is nonzero on absent links")
    offload_sum = allocation.offload.sum(-1)
    for i in torch.nonzero((offload_sum - 1).abs() > tol).flatten().tolist():
        problems.append(f"user {i} offload sums to {float(offload_sum[i])!r}, expected 1")
    power_sum = allocation.power.sum(-1)
    for i in torch.nonzero(power_sum > scenario.params.p_max * (1 + tol)).flatten().tolist():
        problems.append(f"user {i} power sums to {float(power_sum[i])!r} > p_max {scenario.params.p_max}")
    cpu_sum = allocation.cpu_share.sum(0)
    for j in torch.nonzero(cpu_sum > scenario.cpu * (1 + tol)).flatten().tolist():
        problems.append(f"server {j} cpu sums to {float(cpu_sum[j])!r} > capacity {float(scenario.cpu[j])}")
    return problems


def make_feasible(
    batch: Batch, offload: torch.Tensor, power: torch.Tensor, cpu_share: torch.Tensor | None = None
) -> Allocation:
    """Turn any non-negative output into an exactly feasible allocation with finite delay.

    - offload: negatives, non-finite values and absent links are zeroed, links whose rate
      is 0 (no power, or a power that underflows) are dropped (they could never finish),
      and each user's row is renormalised;
      a user left with nothing goes whole to its strongest link, at full power;
    - power: zero wherever nothing is offloaded (it would only interfere), scaled down to p_max;
    - cpu: the KKT split when ``cpu_share`` is None, otherwise the given shares on carrying
      links, scaled down to each server's capacity, with carrying links that got no CPU
      filled in by the KKT split.
    """
    present = batch.link_mask
    offload = torch.nan_to_num(offload, nan=0.0, posinf=0.0).clamp(min=0.0) * present
    power = torch.nan_to_num(power, nan=0.0, posinf=0.0).clamp(min=0.0) * present
    # A power so small that d / rate overflows (e.g. 1e-320 * h) cannot carry data either;
    # dropping such links only removes interference, so the other rates do not fall.
    offload = offload * _can_finish(batch.task_size.unsqueeze(-1), transmission_rates(batch, power))
    row = offload.sum(-1, keepdim=True)
    fallback = one_hot_association(batch, best_link(batch))
    stranded = (row <= 0) & batch.user_mask.unsqueeze(-1)
    offload = torch.where(stranded, fallback, offload / torch.where(row > 0, row, torch.ones_like(row)))
    p_max = per_scenario(batch.p_max, power)
    power = torch.where(stranded, fallback * p_max, power) * (offload > 0)
    power_sum = power.sum(-1, keepdim=True)
    power = power * torch.where(power_sum > p_max, p_max / power_sum.clamp(min=1e-300), torch.ones_like(power_sum))
    return Allocation(offload, power, _feasible_cpu(batch, offload, cpu_share))


def _can_finish(work: torch.Tensor, speed: torch.Tensor) -> torch.Tensor:
    """Where ``work / speed`` is a finite time (speed > 0 and no overflow)."""
    return (speed > 0) & torch.isfinite(work / torch.where(speed > 0, speed, torch.ones_like(speed)))


def _feasible_cpu(batch: Batch, offload: torch.Tensor, cpu_share: torch.Tensor | None) -> torch.Tensor:
    kkt = kkt_cpu_split(batch, offload)
    if cpu_share is None:
        return kkt
    carries = offload > 0
    cpu = torch.nan_to_num(cpu_share, nan=0.0, posinf=0.0).clamp(min=0.0) * carries
    starved = carries & ~_can_finish(per_scenario(batch.cycles_per_bit, offload) * batch.task_size.unsqueeze(-1), cpu)
    if starved.any():
        # Give starved links the KKT share and shrink the rest to make room.
        cpu = torch.where(starved, kkt, cpu)
    used = cpu.sum(-2, keepdim=True)
    capacity = batch.cpu.unsqueeze(-2)
    scale = torch.where(used > capacity, capacity / used.clamp(min=1e-300), torch.ones_like(used))
    return cpu * scale
