"""From LOGNN link scores to an exactly feasible allocation.

``allocate`` normalises a raw-unit batch, runs the network, turns its scores into
decisions with one of the post-processing pipelines, and maps the result back to the
caller's units. ``"paper"`` is the paper's plain softmax output; the others add our
improvements one at a time, so the quality benchmark can show what each one buys.

The heads are read as follows (docs/MODEL.md): the offload scores are the paper's softmax
over each user's links; the CPU scores are the paper's softmax over each server's links;
the power score of a link is p_max·sigmoid(score), the power that link uses *if* it carries
data (the training relaxation, :func:`service.core.problem.relaxed_user_delays`, is built on
that reading).
"""

from __future__ import annotations

import math

import torch

from service.core.model import LOGNN, LinkOutputs, masked_softmax
from service.core.problem import (
    Allocation,
    Batch,
    denormalise,
    fill_server_power,
    kkt_cpu_split,
    make_feasible,
    normalise,
    one_hot_association,
    server_power_control,
    single_move_deltas,
)

PIPELINES = ("paper", "kkt", "associate", "full-power", "improve", "power-control")
DEFAULT_PIPELINE = "improve"
# Rounds of simultaneous single-user moves per ROUND_USERS users (a round moves at most one
# user per pair of servers, so bigger cells need more rounds): the default pipeline's 3 fit
# the 5 ms budget at N = 90, M = 30 (docs/BENCHMARKS.md); power-control spends more.
IMPROVE_ROUNDS = 3
POLISH_ROUNDS = 8
ROUND_USERS = 90
# Per-server power-control iterations of the power-control pipeline (started from the network's powers).
POWER_CONTROL_STEPS = 10


def link_scores(model: LOGNN, canonical: Batch) -> LinkOutputs:
    """Run ``model`` on a canonical-unit batch (cast to the model's dtype and device); the
    scores come back on the batch's device, where the post-processing runs."""
    parameter = next(model.parameters())
    view = canonical.to(parameter.dtype, device=parameter.device)
    scores = model(view.task_size, view.cpu, view.gain, view.noise_power, view.link_mask)
    return LinkOutputs(*(score.to(canonical.gain.device) for score in scores))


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
      network's power for that link, scaled up per server until its strongest sender is at
      p_max (never worse: :func:`service.core.problem.fill_server_power`); every other link is
      exactly 0, CPU by KKT;
    - ``full-power``: as associate, but at p_max (the SPEC's reference post-processing);
    - ``improve`` (default): as associate, then ``IMPROVE_ROUNDS`` rounds (per ``ROUND_USERS``
      users) of exact improving single-user moves at the network's powers;
    - ``power-control``: ``POLISH_ROUNDS`` rounds of moves, then per-server power control.
    """
    if pipeline not in PIPELINES:
        raise ValueError(f"unknown pipeline {pipeline!r}; expected one of {PIPELINES}")
    if pipeline in ("paper", "kkt"):
        soft = paper_allocation(canonical, scores)
        return make_feasible(canonical, soft.offload, soft.power, soft.cpu_share if pipeline == "paper" else None)
    association = network_association(canonical, scores)
    offload = one_hot_association(canonical, association)
    if pipeline == "full-power":
        return Allocation(offload, offload * canonical.p_max.reshape(-1, 1, 1), kkt_cpu_split(canonical, offload))
    power = link_power(canonical, scores)
    if pipeline in ("improve", "power-control"):
        rounds = IMPROVE_ROUNDS if pipeline == "improve" else POLISH_ROUNDS
        rounds = math.ceil(rounds * max(1.0, canonical.gain.shape[-2] / ROUND_USERS))
        association = improve_association(canonical, association, power, rounds)
        offload = one_hot_association(canonical, association)
    power = fill_server_power(canonical, offload, offload * power)
    if pipeline == "power-control":
        power = server_grouped_power(canonical, association, power, POWER_CONTROL_STEPS)
    return Allocation(offload, power, kkt_cpu_split(canonical, offload))


def allocate(model: LOGNN, batch: Batch, pipeline: str = DEFAULT_PIPELINE) -> Allocation:
    """Feasible allocation of a raw-unit float64 batch, in the batch's own units."""
    canonical, scale = normalise(batch)
    with torch.no_grad():
        scores = link_scores(model, canonical)
    return denormalise(postprocess(canonical, scores, pipeline), scale)


def server_grouped_power(
    canonical: Batch, association: torch.Tensor, initial: torch.Tensor, steps: int
) -> torch.Tensor:
    """[B, N, M] powers from per-server power control of a one-hot association.

    Every (scenario, server) pair is one group for :func:`service.core.problem.server_power_control`,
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
    fraction = initial.reshape(size * users, servers)[user_index, server_of] / canonical.p_max[scenario_of]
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


def improve_association(canonical: Batch, association: torch.Tensor, power: torch.Tensor, rounds: int) -> torch.Tensor:
    """[B, N] association after ``rounds`` of simultaneous improving single-user moves.

    Each round scores every (user, server) move exactly (:func:`service.core.problem.single_move_deltas`,
    at the network's link powers) and applies the best improving moves whose servers are
    pairwise disjoint, largest improvement first, so their changes add up: the total delay falls
    strictly with every applied move and never rises.
    """
    association = association.clone()
    for _ in range(rounds):
        delta = single_move_deltas(canonical, association, power)
        change, target = delta.min(-1)
        moved = False
        for scenario in range(association.shape[0]):
            moved |= _apply_disjoint_moves(association[scenario], change[scenario], target[scenario])
        if not moved:
            break
    return association


def _apply_disjoint_moves(association: torch.Tensor, change: torch.Tensor, target: torch.Tensor) -> bool:
    order = torch.argsort(change)
    changes = change[order].tolist()
    users = order.tolist()
    targets = target[order].tolist()
    homes = association[order].tolist()
    touched: set[int] = set()
    moved = False
    for value, user, home, server in zip(changes, users, homes, targets):
        if not value < 0:
            break
        if home in touched or server in touched:
            continue
        touched.update((home, server))
        association[user] = server
        moved = True
    return moved
