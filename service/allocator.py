"""From LOGNN link scores to an exactly feasible allocation.

``allocate`` normalises a raw-unit batch, runs the network, turns its scores into
decisions with one of the post-processing pipelines, and maps the result back to the
caller's units. ``"paper"`` is the paper's plain softmax output; the others add our
improvements one at a time, so the quality benchmark can show what each one buys.

The heads are read as follows (docs/MODEL.md): the offload scores are the paper's softmax
over each user's links; the CPU scores are the paper's softmax over each server's links;
the power score of a link is p_max·sigmoid(score), the power that link uses *if* it carries
data (the training relaxation, :func:`service.problem.relaxed_user_delays`, is built on
that reading).
"""

from __future__ import annotations

import torch

from service.model import LOGNN, LinkOutputs, masked_softmax
from service.problem import (Allocation, Batch, denormalise, kkt_cpu_split, make_feasible, normalise,
                             one_hot_association, optimise_power)

PIPELINES = ("paper", "kkt", "associate", "full-power", "power-control")
DEFAULT_PIPELINE = "power-control"
# Power-control iterations of the default pipeline, started from the network's own powers.
POWER_CONTROL_STEPS = 8


def link_scores(model: LOGNN, canonical: Batch) -> LinkOutputs:
    """Run ``model`` on a canonical-unit batch (cast to the model's dtype)."""
    dtype = next(model.parameters()).dtype
    view = canonical.to(dtype)
    return model(view.task_size, view.cpu, view.gain, view.noise_power, view.link_mask)


def soft_offload(canonical: Batch, scores: LinkOutputs) -> torch.Tensor:
    """[B, N, M] float64 softmax of the offload scores over each user's links."""
    return masked_softmax(scores.offload.double(), canonical.link_mask, dim=-1)


def link_power(canonical: Batch, scores: LinkOutputs) -> torch.Tensor:
    """[B, N, M] float64 power each link would use if it carried data: p_max·sigmoid(score)."""
    power = torch.sigmoid(scores.power.double()) * canonical.p_max.reshape(-1, 1, 1)
    return power * canonical.link_mask


def network_association(canonical: Batch, scores: LinkOutputs) -> torch.Tensor:
    """[B, N] each user's largest-offload link."""
    return scores.offload.masked_fill(~canonical.link_mask, -torch.inf).argmax(-1)


def paper_allocation(canonical: Batch, scores: LinkOutputs) -> Allocation:
    """The plain softmax output: x over each user's links, f over each server's links, and
    power spread in proportion to x (so it sums to at most p_max)."""
    offload = soft_offload(canonical, scores)
    power = link_power(canonical, scores) * offload
    cpu = masked_softmax(scores.cpu.double(), canonical.link_mask, dim=-2) * canonical.cpu.unsqueeze(-2)
    return Allocation(offload, power, cpu)


def postprocess(canonical: Batch, scores: LinkOutputs, pipeline: str = DEFAULT_PIPELINE) -> Allocation:
    """Feasible canonical-unit allocation from ``scores`` with the named pipeline.

    - ``paper``: plain softmax heads, repaired only where feasibility demands it;
    - ``kkt``: as paper, but the CPU is split by the closed-form KKT rule;
    - ``associate``: each user's largest-offload link carries the whole task at the
      network's power for that link, every other link is exactly 0, CPU by KKT;
    - ``full-power``: as associate, but at p_max (the SPEC's reference post-processing);
    - ``power-control``: as associate, then a few steps of per-server power control.
    """
    if pipeline not in PIPELINES:
        raise ValueError(f"unknown pipeline {pipeline!r}; expected one of {PIPELINES}")
    if pipeline in ("paper", "kkt"):
        soft = paper_allocation(canonical, scores)
        return make_feasible(canonical, soft.offload, soft.power, soft.cpu_share if pipeline == "paper" else None)
    offload = one_hot_association(canonical, network_association(canonical, scores))
    if pipeline == "full-power":
        power = offload * canonical.p_max.reshape(-1, 1, 1)
    else:
        power = offload * link_power(canonical, scores)
    if pipeline == "power-control":
        power = optimise_power(canonical, offload, steps=POWER_CONTROL_STEPS, initial=power)
    return Allocation(offload, power, kkt_cpu_split(canonical, offload))


def allocate(model: LOGNN, batch: Batch, pipeline: str = DEFAULT_PIPELINE) -> Allocation:
    """Feasible allocation of a raw-unit float64 batch, in the batch's own units."""
    canonical, scale = normalise(batch)
    with torch.no_grad():
        scores = link_scores(model, canonical)
    return denormalise(postprocess(canonical, scores, pipeline), scale)
