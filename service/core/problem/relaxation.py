"""The smooth training relaxation of the objective (:func:`relaxed_user_delays`).

It differs from :func:`service.core.problem.objective.user_delays` on purpose, in the ways its
docstring names; tests tie it to the exact objective at one-hot offloads.
"""

from __future__ import annotations

import torch

from .objective import LN2, kkt_cpu_split
from .types import Batch, UserDelays, per_scenario


def relaxed_user_delays(
    batch: Batch, offload: torch.Tensor, power: torch.Tensor, rate_floor: float = 1e-9, sqrt_eps: float = 1e-12
) -> UserDelays:
    """A smooth relaxation of the objective for training, exact at one-hot offloads.

    ``power`` [B, N, M] is each link's power *if it carries data*. A link's power interferes
    at its server in proportion to the offload it carries, i.e. the expected interference
    when each user picks one server with probabilities ``offload``; at a one-hot offload
    that is exactly the true interference with idle links silent. The CPU is split by KKT.

    Numerics: a ``rate_floor`` is *added* to every rate (not clamped, so the gradient still
    pushes power up on a starved link) and ``sqrt_eps`` keeps the KKT square root
    differentiable at x = 0; with both, delays and gradients stay finite in float64 even
    at h -> 0 or power -> 0. Call it with float64 tensors.
    """
    mask = batch.link_mask
    offload = offload * mask
    received = power * batch.gain * mask
    heard = offload * received
    interference = (heard.sum(dim=-2, keepdim=True) - heard).clamp(min=0.0)
    sinr = received / (interference + per_scenario(batch.noise_power, received))
    rate = per_scenario(batch.bandwidth, received) * torch.log1p(sinr) / LN2 + rate_floor
    bits = batch.task_size.unsqueeze(-1) * offload
    carries = bits > 0
    zero = torch.zeros_like(bits)
    # Safe denominators on idle links keep torch.where's unselected branch free of 0/0.
    rate = torch.where(carries, rate, torch.ones_like(rate))
    transmission = torch.where(carries, bits / rate, zero)
    cpu = kkt_cpu_split(batch, offload, eps=sqrt_eps)
    cpu = torch.where(carries, cpu, torch.ones_like(cpu))
    computing = torch.where(carries, per_scenario(batch.cycles_per_bit, bits) * bits / cpu, zero)
    return UserDelays(transmission.sum(-1), computing.sum(-1), batch.user_mask)
