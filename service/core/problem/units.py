"""Units: the mapping of a batch to canonical units and of an allocation back (SPEC \"Scale\" rules)."""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch

from .types import Allocation, Batch, per_scenario

# The paper's canonical noise power: normalised gains are expressed relative to it, so a
# scenario in real units lands in the same SNR range as the paper's U(0,1) gains.
CANONICAL_NOISE = 1e-9


@dataclass(frozen=True)
class Scale:
    """How a scenario was mapped to canonical units, so allocations map back exactly.

    Canonical units: bandwidth 1, cycles per bit 1, p_max 1, noise 1e-9, task sizes
    divided by ``task_unit`` (twice their mean), CPU divided by c·b. The objective in
    canonical units is the true one times ``b / task_unit``, so the argmin is unchanged.
    """

    task_unit: torch.Tensor
    cpu_unit: torch.Tensor
    p_max: torch.Tensor
    delay_unit: torch.Tensor


def normalise(batch: Batch) -> tuple[Batch, Scale]:
    """Map a batch to canonical units (see :class:`Scale`); the optimal proportions are unchanged."""
    users = batch.user_mask.sum(-1).clamp(min=1)
    task_unit = 2.0 * (batch.task_size * batch.user_mask).sum(-1) / users
    task_unit = torch.where(task_unit > 0, task_unit, torch.ones_like(task_unit))
    cpu_unit = batch.cycles_per_bit * batch.bandwidth
    gain_unit = batch.p_max * CANONICAL_NOISE / batch.noise_power
    ones = torch.ones_like(batch.bandwidth)
    canonical = replace(
        batch,
        task_size=batch.task_size / task_unit.unsqueeze(-1),
        cpu=batch.cpu / cpu_unit.unsqueeze(-1),
        gain=batch.gain * per_scenario(gain_unit, batch.gain),
        bandwidth=ones,
        noise_power=ones * CANONICAL_NOISE,
        cycles_per_bit=ones,
        p_max=ones,
    )
    return canonical, Scale(task_unit, cpu_unit, batch.p_max, task_unit / batch.bandwidth)


def denormalise(allocation: Allocation, scale: Scale) -> Allocation:
    """Map a canonical-unit allocation back to the scenario's own units."""
    power = allocation.power * per_scenario(scale.p_max, allocation.power)
    cpu = allocation.cpu_share * per_scenario(scale.cpu_unit, allocation.cpu_share)
    return Allocation(allocation.offload, power, cpu)
