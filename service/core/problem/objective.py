"""The exact objective of the MEC delay problem: rates, per-link and per-user delays, the KKT
CPU split and the lower bound, in float64.

Every other module that needs a delay calls these functions, so a predicted delay is the delay.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from .types import Allocation, Batch, Scenario, UserDelays, per_scenario

LN2 = math.log(2.0)


def transmission_rates(batch: Batch, power: torch.Tensor) -> torch.Tensor:
    """[B, N, M] Shannon rate of every link under the interference of its server's band."""
    received = power * batch.gain * batch.link_mask
    # Total minus own loses about 1e-16 of the total in float64, far below the noise power;
    # in float32 it would not be, which is why the objective is always evaluated in float64.
    others = received.sum(dim=-2, keepdim=True) - received
    others = others.clamp(min=0.0)
    sinr = received / (others + per_scenario(batch.noise_power, received))
    return per_scenario(batch.bandwidth, received) * torch.log1p(sinr) / LN2


def link_delays(
    batch: Batch, allocation: Allocation, rate_floor: float = 0.0, cpu_floor: float = 0.0
) -> tuple[torch.Tensor, torch.Tensor]:
    """[B, N, M] transmission and computing delay of every link, SPEC section 1 semantics.

    A link with zero offload contributes exactly 0. A link with positive offload and zero
    rate or CPU is infinite, unless a positive ``rate_floor`` / ``cpu_floor`` is given:
    training passes small floors so the loss stays finite and its gradient keeps pushing
    offload away from such links.
    """
    offload = allocation.offload * batch.link_mask
    carries = offload > 0
    rate = transmission_rates(batch, allocation.power)
    cpu = allocation.cpu_share
    if rate_floor > 0:
        rate = rate.clamp(min=rate_floor)
    if cpu_floor > 0:
        cpu = cpu.clamp(min=cpu_floor)
    # Safe denominators keep the unselected branch finite, so gradients through
    # torch.where never see 0 * inf.
    rate = torch.where(carries, rate, torch.ones_like(rate))
    cpu = torch.where(carries, cpu, torch.ones_like(cpu))
    bits = batch.task_size.unsqueeze(-1) * offload
    zero = torch.zeros_like(bits)
    transmission = torch.where(carries, bits / rate, zero)
    computing = torch.where(carries, per_scenario(batch.cycles_per_bit, bits) * bits / cpu, zero)
    return transmission, computing


def user_delays(batch: Batch, allocation: Allocation, rate_floor: float = 0.0, cpu_floor: float = 0.0) -> UserDelays:
    """Per-user transmission and computing delay; see :func:`link_delays` for the semantics."""
    transmission, computing = link_delays(batch, allocation, rate_floor, cpu_floor)
    return UserDelays(transmission.sum(-1), computing.sum(-1), batch.user_mask)


def kkt_cpu_split(batch: Batch, offload: torch.Tensor, eps: float = 0.0) -> torch.Tensor:
    """[B, N, M] the CPU split minimising computing delay for a fixed offload.

    f_ij = f_j sqrt(d_i x_ij) / sum_k sqrt(d_k x_kj). A positive ``eps`` inside the square
    root keeps its gradient finite at x = 0 during training; it is 0 for exact answers.
    """
    weight = torch.sqrt(batch.task_size.unsqueeze(-1) * offload * batch.link_mask + eps)
    weight = weight * batch.link_mask
    load = weight.sum(dim=-2, keepdim=True)
    share = weight / torch.where(load > 0, load, torch.ones_like(load))
    return share * batch.cpu.unsqueeze(-2)


def server_computing_delay(batch: Batch, offload: torch.Tensor) -> torch.Tensor:
    """[B, M] server j's total computing delay under the KKT split: c (sum_i sqrt(d_i x_ij))^2 / f_j."""
    root = torch.sqrt(batch.task_size.unsqueeze(-1) * offload * batch.link_mask).sum(-2)
    cpu = torch.where(batch.server_mask, batch.cpu, torch.ones_like(batch.cpu))
    return per_scenario(batch.cycles_per_bit, root) * root.square() / cpu


def computing_lower_bound(batch: Batch) -> torch.Tensor:
    """[B] mean delay >= c (sum_i sqrt d_i)^2 / (N sum_j f_j), SPEC section 1."""
    roots = torch.sqrt(batch.task_size * batch.user_mask).sum(-1)
    users = batch.user_mask.sum(-1).clamp(min=1)
    return batch.cycles_per_bit * roots.square() / (users * (batch.cpu * batch.server_mask).sum(-1))


@dataclass(frozen=True)
class DelayReport:
    """The float64 delay of one allocation: per-user parts and the three summaries."""

    transmission: torch.Tensor
    computing: torch.Tensor

    @property
    def per_user(self) -> torch.Tensor:
        return self.transmission + self.computing

    @property
    def mean(self) -> float:
        return float(self.per_user.mean())

    @property
    def total(self) -> float:
        return float(self.per_user.sum())

    @property
    def max(self) -> float:
        return float(self.per_user.max())

    @property
    def finite(self) -> bool:
        return bool(torch.isfinite(self.per_user).all())


def evaluate(scenario: Scenario, allocation: Allocation) -> DelayReport:
    """Exact float64 delay of one allocation of one scenario (infinite delays are kept)."""
    batch = scenario.as_batch()
    exact = Allocation(
        *(t.to(torch.float64) for t in (allocation.offload, allocation.power, allocation.cpu_share))
    ).batched()
    delays = user_delays(batch, exact)
    return DelayReport(delays.transmission[0], delays.computing[0])


def batch_mean_delay(batch: Batch, allocation: Allocation) -> torch.Tensor:
    """[B] exact mean delay per scenario of a batched allocation."""
    return user_delays(batch, allocation).mean()
