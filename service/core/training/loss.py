"""The unsupervised training losses, each derived from the exact objective (docs/MODEL.md).

All of them are log(mean delay / computing lower bound) of some allocation, so every size
and unit system sits on one scale and one bad scenario cannot dominate a batch. They differ
from the exact objective only in the named ways below, and tests tie each one to it:

- :func:`training_loss`: the service's loss, on :func:`relaxed_user_delays` (expected
  interference, rate floor, KKT CPU);
- :func:`soft_allocation_loss`: the paper's loss, the exact objective of the softmax
  allocation with small rate and CPU floors;
- the CPU head's term inside :func:`training_loss`: the computing part alone.
"""

from __future__ import annotations

import torch

from service.core.model import LOGNN, LinkOutputs, masked_softmax
from service.core.postprocess import link_power, link_scores, soft_offload
from service.core.problem import (
    Allocation,
    Batch,
    computing_lower_bound,
    link_delays,
    normalise,
    relaxed_user_delays,
    user_delays,
)

from .config import TrainConfig


def training_loss(model: LOGNN, batch: Batch, config: TrainConfig) -> torch.Tensor:
    """Scalar loss of a raw-unit batch: mean over scenarios of log(relaxed delay / lower bound).

    The network runs in float32; its scores are cast to float64 before the objective, so a
    rate near 0 gives a large but finite delay instead of an overflow. Dividing by the
    computing lower bound puts every size and unit system on one scale, and the log keeps
    one bad scenario from dominating a batch. A second, small term trains the CPU head on
    the detached offload so the paper's softmax pipeline stays meaningful.
    """
    canonical, _ = normalise(batch)
    scores = link_scores(model, canonical)
    offload = soft_offload(canonical, scores)
    power = link_power(canonical, scores)
    delays = relaxed_user_delays(canonical, offload, power, config.rate_floor, config.sqrt_eps)
    bound = computing_lower_bound(canonical)
    loss = log_ratio_to_bound(delays.mean(), canonical).mean()
    if config.cpu_head_weight > 0:
        loss = loss + config.cpu_head_weight * _cpu_head_loss(canonical, scores, offload.detach(), bound, config)
    return loss


def _cpu_head_loss(
    canonical: Batch, scores: LinkOutputs, offload: torch.Tensor, bound: torch.Tensor, config: TrainConfig
) -> torch.Tensor:
    cpu = masked_softmax(scores.cpu.double(), canonical.link_mask, dim=-2) * canonical.cpu.unsqueeze(-2)
    ones = torch.ones_like(offload)
    _, computing = link_delays(canonical, Allocation(offload, ones, cpu), cpu_floor=config.rate_floor)
    per_user = computing.sum(-1).masked_fill(~canonical.user_mask, 0.0).sum(-1)
    return torch.log(per_user / canonical.user_mask.sum(-1) / bound).mean()


def log_ratio_to_bound(mean_delay: torch.Tensor, canonical: Batch) -> torch.Tensor:
    """[B] log(mean delay / computing lower bound), the common scale of every loss here."""
    return torch.log(mean_delay / computing_lower_bound(canonical))


def soft_allocation_loss(canonical: Batch, soft: Allocation, floor: float = 1e-9) -> torch.Tensor:
    """[B] the paper's unsupervised loss: the exact objective of a soft (softmax) allocation,
    with ``floor`` clamping rates and CPU shares from below so the loss stays finite."""
    delays = user_delays(canonical, soft, rate_floor=floor, cpu_floor=floor).mean()
    return log_ratio_to_bound(delays, canonical)
