"""The unsupervised training losses, each derived from the exact objective (docs/MODEL.md).

All of them are log(mean delay / computing lower bound) of some allocation, so every size
and unit system sits on one scale and one bad scenario cannot dominate a batch. They differ
from the exact objective only in the named ways below, and tests tie each one to it:

- :func:`training_loss`: the service's loss, on :func:`relaxed_user_delays` (expected
  interference, conditional power, rate floor, KKT CPU);
- :func:`soft_allocation_loss`: the paper's loss, the exact objective of the softmax
  allocation with small rate and CPU floors;
- the CPU head's term inside :func:`training_loss`: the computing part alone, with the
  paper's softmax CPU split.
"""

from __future__ import annotations

import torch

from service.core.model import LOGNN, LinkOutputs
from service.core.postprocess import link_power, link_scores, soft_offload
from service.core.problem import Allocation, Batch, computing_lower_bound, normalise, relaxed_user_delays, user_delays
from service.core.problem.objective import share_delay
from service.core.problem.segment import segment_softmax, segment_sum

from .config import TrainConfig


def training_loss(model: LOGNN, batch: Batch, config: TrainConfig, weights: torch.Tensor | None = None) -> torch.Tensor:
    """Scalar loss of a raw-unit batch: mean over scenarios of log(relaxed delay / lower bound),
    or their sum weighted by ``weights`` [B] (a fine-tune's share of traffic and replay).

    The network runs in float32; its scores are cast to float64 before the objective, so a
    rate near 0 gives a large but finite delay instead of an overflow. A second, small term
    trains the CPU head on the detached offload so the paper's softmax pipeline stays
    meaningful.
    """
    canonical, _ = normalise(batch)
    scores = link_scores(model, canonical)
    offload, local = soft_offload(canonical, scores)
    power = link_power(canonical, scores)
    delays = relaxed_user_delays(canonical, offload, local, power, config.rate_floor, config.sqrt_eps)
    per_scenario = log_ratio_to_bound(delays.mean(), canonical)
    if config.cpu_head_weight > 0:
        cpu_term = cpu_head_loss(canonical, scores, offload.detach(), config.rate_floor)
        per_scenario = per_scenario + config.cpu_head_weight * cpu_term
    if weights is None:
        return per_scenario.mean()
    return (per_scenario * weights.to(per_scenario.dtype)).sum()


def cpu_head_loss(canonical: Batch, scores: LinkOutputs, offload: torch.Tensor, floor: float) -> torch.Tensor:
    """[B] log(mean computing delay / lower bound) of the paper's softmax CPU split for a fixed
    offload [E], CPU shares clamped to ``floor`` from below (transmission is left out)."""
    share = segment_softmax(scores.cpu, canonical.link_server, canonical.num_servers)
    cpu = (share * canonical.cpu[canonical.link_server]).clamp(min=floor)
    bits = canonical.task_size[canonical.link_user] * offload
    computing = share_delay(canonical.per_link(canonical.cycles_per_bit) * bits, offload, cpu)
    per_user = segment_sum(computing, canonical.link_user, canonical.num_users)
    scenario_total = segment_sum(per_user, canonical.user_scenario, canonical.num_scenarios)
    users = (canonical.user_offsets[1:] - canonical.user_offsets[:-1]).clamp(min=1).to(per_user.dtype)
    return torch.log(scenario_total / users / computing_lower_bound(canonical))


def log_ratio_to_bound(mean_delay: torch.Tensor, canonical: Batch) -> torch.Tensor:
    """[B] log(mean delay / computing lower bound), the common scale of every loss here."""
    return torch.log(mean_delay / computing_lower_bound(canonical))


def soft_allocation_loss(canonical: Batch, soft: Allocation, floor: float = 1e-9) -> torch.Tensor:
    """[B] the paper's unsupervised loss: the exact objective of a soft (softmax) allocation,
    with CPU shares raised by ``floor`` so the loss stays finite (a softmax gives every link a
    positive power, so its rates are positive already)."""
    floored = Allocation(soft.offload, soft.power, soft.cpu_share + floor, soft.local_offload)
    return log_ratio_to_bound(user_delays(canonical, floored).mean(), canonical)
