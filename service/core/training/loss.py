"""The unsupervised training loss: the relaxed delay objective of a batch, plus the CPU head's term."""

from __future__ import annotations

import torch

from service.core.model import LOGNN, LinkOutputs, masked_softmax
from service.core.postprocess import link_power, link_scores, soft_offload
from service.core.problem import Allocation, Batch, computing_lower_bound, link_delays, normalise, relaxed_user_delays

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
    loss = torch.log(delays.mean() / bound).mean()
    if config.cpu_head_weight > 0:
        loss = loss + config.cpu_head_weight * _cpu_head_loss(canonical, scores, offload.detach(), bound, config)
    return loss


def _cpu_head_loss(canonical: Batch, scores, offload: torch.Tensor, bound: torch.Tensor,
                   config: TrainConfig) -> torch.Tensor:
    cpu = masked_softmax(scores.cpu.double(), canonical.link_mask, dim=-2) * canonical.cpu.unsqueeze(-2)
    ones = torch.ones_like(offload)
    _, computing = link_delays(canonical, Allocation(offload, ones, cpu), cpu_floor=config.rate_floor)
    per_user = computing.sum(-1).masked_fill(~canonical.user_mask, 0.0).sum(-1)
    return torch.log(per_user / canonical.user_mask.sum(-1) / bound).mean()

