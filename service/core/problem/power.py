"""Power decisions for a one-hot association: the per-server power fill and per-server power control."""

from __future__ import annotations

import math

import torch

from .objective import LN2
from .types import Batch, per_scenario


def fill_server_power(batch: Batch, offload: torch.Tensor, power: torch.Tensor) -> torch.Tensor:
    """[B, N, M] powers scaled up, server by server, until the strongest sender is at p_max.

    For an allocation where every user carries data on one link only. Scaling every power
    on one server's band by the same factor above 1 raises every SINR there, since
    q_i / (sum_k q_k + noise) grows with the factor, and it touches no other server, so the
    result is never worse. A lone user on a server always ends at full power.
    """
    carried = power * ((offload > 0) & batch.link_mask)
    peak = carried.amax(dim=-2, keepdim=True)
    p_max = per_scenario(batch.p_max, carried)
    factor = torch.where(peak > 0, p_max / peak.clamp(min=1e-300), torch.ones_like(peak))
    return (carried * factor.clamp(min=1.0)).minimum(p_max)


# Received SNRs below this carry no useful rate; the floor keeps logs and steps finite.
_LOG_FLOOR = math.log(1e-30)


def server_power_control(
    task_size: torch.Tensor,
    snr: torch.Tensor,
    members: torch.Tensor,
    bandwidth: float = 1.0,
    steps: int = 30,
    initial: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Power control for ``C`` independent groups of users, each sharing one server's band.

    ``task_size`` [C, K] and ``snr`` [C, K] describe each group's members: task size and the
    SNR of the member's link at full power, h p_max / sigma2; ``members`` [C, K] bool marks
    real members (padding slots are ignored). Returns the power of every member as a
    fraction of p_max [C, K] (0 on padding) and each group's total transmission delay [C],
    sum_k d_k / (b log2(1 + SINR_k)), which is what :func:`link_delays` gives for those powers.

    Received powers are optimised in log space with Adam-style normalised steps on an
    analytic gradient, from two starts at once -- every member received at the weakest
    member's full-power level (a good start when interference dominates, as with the
    paper's gains), and full power (good when noise dominates) -- plus ``initial`` [C, K]
    (fractions of p_max) when given. The best iterate of any start is returned, so the
    answer is never worse than any start; the step schedule does not depend on ``steps``,
    so more steps never give a worse answer.
    """
    snr = snr * members
    level = snr.masked_fill(~members, math.inf).amin(-1, keepdim=True).expand_as(snr)
    starts = [level, snr] + ([initial.clamp(max=1.0) * snr] if initial is not None else [])
    count = len(starts)
    mask = members.repeat(count, 1)
    log_cap = snr.repeat(count, 1).clamp(min=1e-300).log()
    log_received = torch.minimum(torch.cat(starts).clamp(min=1e-300).log().clamp(min=_LOG_FLOOR), log_cap)
    received = log_received.exp() * mask
    scaled_bits = (task_size * members).repeat(count, 1) * (LN2 / bandwidth)
    padding = (~mask).to(received.dtype)
    best_delay = torch.full((received.shape[0],), math.inf, dtype=received.dtype)
    best_log = log_received
    moment = torch.zeros_like(received)
    second = torch.zeros_like(received)
    step_size = 0.5
    for step in range(steps + 1):
        delay, gradient = _group_delay_and_gradient(scaled_bits, received, padding)
        improved = delay < best_delay
        best_delay = torch.where(improved, delay, best_delay)
        best_log = torch.where(improved.unsqueeze(-1), log_received, best_log)
        if step == steps:
            break
        moment.mul_(0.8).add_(gradient, alpha=0.2)
        second.mul_(0.95).addcmul_(gradient, gradient, value=0.05)
        scale = step_size / (1 - 0.8 ** (step + 1))
        denominator = (second / (1 - 0.95 ** (step + 1))).sqrt_().add_(1e-12)
        log_received = torch.minimum((log_received - scale * moment / denominator).clamp_(min=_LOG_FLOOR), log_cap)
        received = log_received.exp() * mask
        step_size *= 0.93
    delay, choice = best_delay.reshape(count, -1).min(0)
    # Fractions from log differences, so a member held at its cap gets exactly p_max.
    best_log = (best_log - log_cap).reshape(count, *snr.shape)
    best_log = best_log.gather(0, choice.reshape(1, -1, 1).expand(1, *snr.shape))[0]
    fraction = torch.where(members, best_log.exp(), torch.zeros_like(best_log)).clamp(max=1.0)
    return fraction, delay


def _group_delay_and_gradient(
    scaled_bits: torch.Tensor, received: torch.Tensor, padding: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """[C] transmission delay of groups with received SNRs ``received`` [C, K], and its
    gradient [C, K] with respect to log ``received``; ``scaled_bits`` = d ln2 / b (0 on
    padding), ``padding`` = 1.0 on padding slots.

    With I = 1 + sum_k q_k, member k's rate in nats is L_k = log1p(q_k / (I - q_k)); the
    derivative of sum_i d_i ln2 / (b L_i) in q_k is A - w_k / (I - q_k), where
    w_i = d_i ln2 / (b L_i^2) and A = sum_i w_i q_i / (I (I - q_i)).
    """
    total = received.sum(-1, keepdim=True)
    others = (total - received).clamp_(min=0.0).add_(1.0)
    nats = torch.log1p(received / others).add_(padding)
    per_member = scaled_bits / nats
    weight = per_member / nats
    shared = (weight * received / others).sum(-1, keepdim=True) / (1.0 + total)
    gradient = received * (shared - weight / others)
    return per_member.sum(-1), gradient.nan_to_num_(nan=0.0, posinf=0.0, neginf=0.0)
