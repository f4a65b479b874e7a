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
                             one_hot_association, server_power_control)

PIPELINES = ("paper", "kkt", "associate", "full-power", "power-control")
DEFAULT_PIPELINE = "power-control"
# Per-server power-control iterations of the power-control pipeline (started from the network's powers).
POWER_CONTROL_STEPS = 10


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
    association = network_association(canonical, scores)
    offload = one_hot_association(canonical, association)
    if pipeline == "full-power":
        power = offload * canonical.p_max.reshape(-1, 1, 1)
    else:
        power = offload * link_power(canonical, scores)
    if pipeline == "power-control":
        power = server_grouped_power(canonical, association, power, POWER_CONTROL_STEPS)
    return Allocation(offload, power, kkt_cpu_split(canonical, offload))


def allocate(model: LOGNN, batch: Batch, pipeline: str = DEFAULT_PIPELINE) -> Allocation:
    """Feasible allocation of a raw-unit float64 batch, in the batch's own units."""
    canonical, scale = normalise(batch)
    with torch.no_grad():
        scores = link_scores(model, canonical)
    return denormalise(postprocess(canonical, scores, pipeline), scale)


def server_grouped_power(canonical: Batch, association: torch.Tensor, initial: torch.Tensor,
                         steps: int) -> torch.Tensor:
    """[B, N, M] powers from per-server power control of a one-hot association.

    Every (scenario, server) pair is one group for :func:`service.problem.server_power_control`,
    started from ``initial`` [B, N, M] (the network's powers) among its other starts, so the
    result is never worse than the network's own powers.
    """
    size, users, servers = canonical.gain.shape
    real = canonical.user_mask.reshape(-1)
    group = (torch.arange(size).unsqueeze(-1) * servers + association).reshape(-1)[real]
    user_index = torch.arange(size * users)[real]
    order = torch.argsort(group, stable=True)
    group, user_index = group[order], user_index[order]
    counts = torch.bincount(group, minlength=size * servers)
    slot = torch.arange(group.shape[0]) - (torch.cumsum(counts, 0) - counts)[group]
    width = int(counts.max())
    scenario_of = user_index // users
    server_of = group % servers
    flat_gain = canonical.gain.reshape(size * users, servers)[user_index, server_of]
    snr = flat_gain * canonical.p_max[scenario_of] / canonical.noise_power[scenario_of]
    fraction = (initial.reshape(size * users, servers)[user_index, server_of]
                / canonical.p_max[scenario_of])
    shape = (size * servers, width)
    members = torch.zeros(shape, dtype=torch.bool)
    members[group, slot] = True
    task = torch.zeros(shape, dtype=canonical.gain.dtype)
    task[group, slot] = canonical.task_size.reshape(-1)[user_index]
    snr_table = torch.zeros_like(task)
    snr_table[group, slot] = snr
    start = torch.zeros_like(task)
    start[group, slot] = fraction
    tuned, _ = server_power_control(task, snr_table, members, steps=steps, initial=start)
    power = torch.zeros(size * users, servers, dtype=canonical.gain.dtype)
    power[user_index, server_of] = tuned[group, slot] * canonical.p_max[scenario_of]
    return power.reshape(size, users, servers)
