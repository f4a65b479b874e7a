"""From LOGNN link scores to an exactly feasible allocation.

``allocate`` normalises a raw-unit batch, runs the network, turns its scores into
decisions with one of the post-processing pipelines, and maps the result back to the
caller's units. ``"paper"`` is the paper's plain softmax heads; the others add our
improvements one at a time, so the quality benchmark can show what each one buys.
"""

from __future__ import annotations

import torch

from service.model import LOGNN, LinkOutputs, masked_softmax
from service.problem import (Allocation, Batch, denormalise, kkt_cpu_split, make_feasible, normalise,
                             one_hot_association, optimise_power)

PIPELINES = ("paper", "kkt", "associate", "power-control")
DEFAULT_PIPELINE = "power-control"


def link_scores(model: LOGNN, canonical: Batch) -> LinkOutputs:
    """Run ``model`` on a canonical-unit batch (cast to the model's dtype)."""
    dtype = next(model.parameters()).dtype
    view = canonical.to(dtype)
    return model(view.task_size, view.cpu, view.gain, view.noise_power, view.link_mask)


def paper_allocation(canonical: Batch, scores: LinkOutputs) -> Allocation:
    """The paper's heads: softmax over each user's links for x and p, over each server's for f."""
    mask = canonical.link_mask
    offload = masked_softmax(scores.offload.double(), mask, dim=-1)
    power = masked_softmax(scores.power.double(), mask, dim=-1) * canonical.p_max.reshape(-1, 1, 1)
    cpu = masked_softmax(scores.cpu.double(), mask, dim=-2) * canonical.cpu.unsqueeze(-2)
    return Allocation(offload, power, cpu)


def postprocess(canonical: Batch, scores: LinkOutputs, pipeline: str = DEFAULT_PIPELINE) -> Allocation:
    """Feasible canonical-unit allocation from ``scores`` with the named pipeline.

    - ``paper``: plain softmax heads, repaired only where feasibility demands it;
    - ``kkt``: as paper, but the CPU is split by the closed-form KKT rule;
    - ``associate``: each user's largest-offload link carries the whole task at full power,
      every other link is exactly 0, CPU by KKT;
    - ``power-control``: as associate, then per-server power control.
    """
    if pipeline not in PIPELINES:
        raise ValueError(f"unknown pipeline {pipeline!r}; expected one of {PIPELINES}")
    soft = paper_allocation(canonical, scores)
    if pipeline == "paper":
        return make_feasible(canonical, soft.offload, soft.power, soft.cpu_share)
    if pipeline == "kkt":
        return make_feasible(canonical, soft.offload, soft.power)
    offload = one_hot_association(canonical, scores.offload.masked_fill(~canonical.link_mask, -torch.inf).argmax(-1))
    power = offload * canonical.p_max.reshape(-1, 1, 1)
    if pipeline == "power-control":
        power = optimise_power(canonical, offload, initial=power)
    return Allocation(offload, power, kkt_cpu_split(canonical, offload))


def allocate(model: LOGNN, batch: Batch, pipeline: str = DEFAULT_PIPELINE) -> Allocation:
    """Feasible allocation of a raw-unit float64 batch, in the batch's own units."""
    canonical, scale = normalise(batch)
    with torch.no_grad():
        scores = link_scores(model, canonical)
    return denormalise(postprocess(canonical, scores, pipeline), scale)
