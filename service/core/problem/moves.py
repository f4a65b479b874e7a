"""Exact single-user moves of a one-hot association: the change of the total delay of every move."""

from __future__ import annotations

import math

import torch

from .objective import LN2
from .types import Batch, one_hot_association


def single_move_deltas(batch: Batch, association: torch.Tensor, link_power: torch.Tensor) -> torch.Tensor:
    """[B, N, M] change of the *total* delay if user i alone moved its whole task to server j.

    ``association`` [B, N] is each user's server; ``link_power`` [B, N, M] the power a link
    uses when it carries the task (the other users keep theirs, idle links are silent);
    the CPU is split by KKT before and after. Moves touching disjoint pairs of servers do not
    interact, so their deltas add up exactly. Entries for the current server, absent links
    and padded users are +inf; a move whose new rate is 0 is +inf too.
    """
    mask = batch.link_mask
    users = batch.user_mask
    received = link_power * batch.gain * mask
    chosen = one_hot_association(batch, association)
    own = (received * chosen).sum(-1)
    total = (received * chosen).sum(-2)
    noise = batch.noise_power.unsqueeze(-1)
    scale = (LN2 / batch.bandwidth).unsqueeze(-1)
    task = batch.task_size * users
    home_total = total.gather(-1, association)
    transmission = torch.where(users, task * scale / torch.log1p(own / (home_total - own + noise)), 0.0)
    server_transmission = (chosen * transmission.unsqueeze(-1)).sum(-2)
    roots = torch.sqrt(task)
    load = (chosen * roots.unsqueeze(-1)).sum(-2)
    cycles = batch.cycles_per_bit.unsqueeze(-1)
    cpu = torch.where(batch.server_mask, batch.cpu, torch.ones_like(batch.cpu))
    server_cost = server_transmission + cycles * load.square() / cpu
    # Row i, column k: user k's transmission delay once user i leaves (same server only) ...
    same = (association.unsqueeze(-1) == association.unsqueeze(-2)) & users.unsqueeze(-1) & users.unsqueeze(-2)
    same &= ~torch.eye(association.shape[-1], dtype=torch.bool).unsqueeze(0)
    left = (home_total - own).unsqueeze(-2) - own.unsqueeze(-1)
    after_leave = _delay_or_zero(
        task.unsqueeze(-2), own.unsqueeze(-2), left.clamp(min=0.0), noise.unsqueeze(-1), scale.unsqueeze(-1), same
    )
    home_load = load.gather(-1, association)
    home_cpu = cpu.gather(-1, association)
    leave_cost = after_leave.sum(-1) + cycles * (home_load - roots).clamp(min=0.0).square() / home_cpu
    # ... and once user i joins user k's server, adding its received power there.
    joining = received.gather(-1, association.unsqueeze(-2).expand(-1, association.shape[-1], -1))
    others = (home_total - own).unsqueeze(-2) + joining
    real = users.unsqueeze(-1) & users.unsqueeze(-2)
    after_join = _delay_or_zero(
        task.unsqueeze(-2), own.unsqueeze(-2), others, noise.unsqueeze(-1), scale.unsqueeze(-1), real
    )
    join_transmission = after_join @ chosen + _delay_or_zero(
        task.unsqueeze(-1), received, total.unsqueeze(-2), noise.unsqueeze(-1), scale.unsqueeze(-1), mask
    )
    join_cost = join_transmission + cycles.unsqueeze(-1) * (
        load.unsqueeze(-2) + roots.unsqueeze(-1)
    ).square() / cpu.unsqueeze(-2)
    home_cost = server_cost.gather(-1, association)
    delta = leave_cost.unsqueeze(-1) + join_cost - home_cost.unsqueeze(-1) - server_cost.unsqueeze(-2)
    allowed = mask & (chosen == 0) & (received > 0)
    return torch.where(allowed, torch.nan_to_num(delta, nan=math.inf), math.inf)


def _delay_or_zero(
    task: torch.Tensor,
    received: torch.Tensor,
    interference: torch.Tensor,
    noise: torch.Tensor,
    scale: torch.Tensor,
    where: torch.Tensor,
) -> torch.Tensor:
    """d ln2 / (b ln(1 + received / (interference + noise))) where ``where``, else 0 (inf at rate 0)."""
    rate = torch.log1p(received / (interference + noise))
    return torch.where(where, task * scale / rate, 0.0)
