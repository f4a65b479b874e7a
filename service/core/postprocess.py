"""From LOGNN link scores to an exactly feasible allocation, never worse than a cheap heuristic.

``allocate`` normalises a raw-unit batch, runs the network, turns its scores into decisions
with one of the post-processing pipelines, checks the result against a cheap deterministic
heuristic on the exact objective, and maps the winner back to the caller's units.
``"paper"`` is the paper's plain softmax output; the others add our improvements one at a
time, so the quality benchmark can show what each one buys.

The heads are read as follows (docs/MODEL.md): the offload scores are a softmax over each
user's links plus, where the device has a CPU, its local option; the CPU scores are the
paper's softmax over each server's links; the power score of a link is p_max·sigmoid(score),
the power that link uses *if* it carries data (the training relaxation,
:func:`service.core.problem.relaxed_user_delays`, is built on that reading).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from service.core.model import LOGNN, LinkOutputs
from service.core.problem import (
    LOCAL,
    Allocation,
    Batch,
    denormalise,
    improve,
    kkt_cpu_split,
    make_feasible,
    normalise,
    one_hot,
    user_delays,
)
from service.core.problem.compiled_moves import association_totals
from service.core.problem.compiled_post import (
    compiled_best_snr_choice,
    compiled_fill_server_power,
    compiled_grouped_power,
    compiled_one_hot_allocation,
    network_association_start,
)
from service.core.problem.segment import segment_max, segment_softmax, segment_sum

PIPELINES = ("paper", "kkt", "associate", "full-power", "improve", "power-control")
DEFAULT_PIPELINE = "power-control"
ONE_HOT_PIPELINES = ("associate", "full-power", "improve", "power-control")
# Rounds of simultaneous single-user moves per ROUND_USERS users of the scenario, at most
# MAX_ROUNDS (a round moves at most one user per pair of servers, so bigger cells need more
# rounds; the rounds stop early once nothing improves). The network's association is a start,
# not an answer: it agrees with local search's on 18-44 % of the users of the paper-scale
# families, and 3 rounds per 90 users left the paper draw at M = 60-100 at 1.16 x local
# search and the 0.01-10 CPU draw at 1.06 x; 12 rounds (at most 48) bring both within 1 %.
MOVE_ROUNDS = 12
ROUND_USERS = 90
MAX_ROUNDS = 48
# Per-server power-control iterations of the power-control pipeline (started from the network's powers).
POWER_CONTROL_STEPS = 10
# Names of the candidates an answer can come from (reported as the answer's ``pipeline``).
NETWORK = "network"
FLOOR = "best-snr floor"
# The stages of :func:`decide`, in order, as its ``stage_done`` callback names them.
DECIDE_STAGES = ("normalise", "forward", "post-processing", "denormalise")


def link_scores(model: LOGNN, canonical: Batch) -> LinkOutputs:
    """Run ``model`` on a canonical-unit batch (cast to the model's dtype and device); the
    scores come back as float64 on the batch's device, where the post-processing runs."""
    parameter = next(model.parameters())
    scores = model(canonical.to(parameter.dtype, device=parameter.device))
    return LinkOutputs(*(score.to(canonical.gain.device, torch.float64) for score in scores))


def soft_offload(canonical: Batch, scores: LinkOutputs) -> tuple[torch.Tensor, torch.Tensor]:
    """(offload [E], local [U]): a softmax over each user's links and, where the device has
    a CPU, its local option; a user's shares sum to 1."""
    users = canonical.num_users
    local_score = torch.where(canonical.has_local, scores.local, -math.inf)
    peak = torch.maximum(segment_max(scores.offload.detach(), canonical.link_user, users), local_score.detach()).clamp(
        min=-1e30
    )
    link_weight = torch.exp(scores.offload - peak[canonical.link_user])
    local_weight = torch.where(canonical.has_local, torch.exp(local_score - peak), 0.0)
    total = segment_sum(link_weight, canonical.link_user, users) + local_weight
    total = total.clamp(min=1e-300)
    return link_weight / total[canonical.link_user], local_weight / total


def link_power(canonical: Batch, scores: LinkOutputs) -> torch.Tensor:
    """[E] the power each link would use if it carried data: p_max·sigmoid(score)."""
    return torch.sigmoid(scores.power) * canonical.per_link(canonical.p_max)


def network_choice(canonical: Batch, scores: LinkOutputs) -> torch.Tensor:
    """[U] each user's largest-offload option: a link index, or LOCAL."""
    offload, local = soft_offload(canonical, scores)
    peak = segment_max(offload, canonical.link_user, canonical.num_users, empty=0.0)
    is_peak = offload >= peak[canonical.link_user]
    links = torch.arange(canonical.num_links)
    first = torch.full((canonical.num_users,), canonical.num_links, dtype=torch.int64)
    first = first.scatter_reduce(0, canonical.link_user[is_peak], links[is_peak], "amin")
    return torch.where((local > peak) | (first == canonical.num_links), LOCAL, first)


def paper_allocation(canonical: Batch, scores: LinkOutputs) -> Allocation:
    """The plain softmax output: x over each user's options, f over each server's links, and
    power spread in proportion to x (so it sums to at most p_max)."""
    offload, local = soft_offload(canonical, scores)
    power = link_power(canonical, scores) * offload
    share = segment_softmax(scores.cpu, canonical.link_server, canonical.num_servers)
    return Allocation(offload, power, share * canonical.cpu[canonical.link_server], local)


def rounds_for(canonical: Batch, base: int) -> torch.Tensor:
    """[B] move rounds per scenario: ``base`` per ROUND_USERS users, at most MAX_ROUNDS. Per
    scenario, so a cell gets the same rounds (and answer) alone or batched with bigger ones."""
    # In numpy: the same float64 operations as torch's, without its per-operation overhead.
    users = np.diff(canonical.user_offsets.cpu().numpy()).astype(np.float64)
    rounds = np.ceil(base * np.maximum(users / ROUND_USERS, 1.0)).astype(np.int64)
    return torch.from_numpy(np.minimum(rounds, MAX_ROUNDS))


def one_hot_allocation(canonical: Batch, choice: torch.Tensor, power: torch.Tensor) -> Allocation:
    """The allocation of an association with per-link powers: whole tasks, KKT CPU (the
    compiled :func:`tensor_one_hot_allocation`, the same bits)."""
    return compiled_one_hot_allocation(canonical, choice, power)


def tensor_one_hot_allocation(canonical: Batch, choice: torch.Tensor, power: torch.Tensor) -> Allocation:
    """:func:`one_hot_allocation` in tensor operations (the reference of its kernel)."""
    offload, local = one_hot(canonical, choice)
    return Allocation(offload, torch.where(offload > 0, power, 0.0), kkt_cpu_split(canonical, offload), local)


def polish_association(
    canonical: Batch, choice: torch.Tensor, power: torch.Tensor, pipeline: str
) -> tuple[torch.Tensor, torch.Tensor]:
    """(association [U], per-link powers [E]) after the one-hot post-processing of an
    association ``choice`` [U] with candidate powers ``power`` [E] (the power each link would
    use) by ``pipeline`` (see :func:`postprocess`); only the chosen links' powers matter.
    The power fill and control run compiled (:mod:`service.core.problem.compiled_post`):
    the bits of :func:`service.core.problem.fill_server_power` and
    :func:`service.core.problem.grouped_power`."""
    if pipeline == "full-power":
        return choice, canonical.per_link(canonical.p_max)
    if pipeline in ("improve", "power-control"):
        choice = improve(canonical, choice, power, rounds_for(canonical, MOVE_ROUNDS))
    filled = compiled_fill_server_power(canonical, choice, power)
    if pipeline == "power-control":
        filled = compiled_grouped_power(canonical, choice, filled, POWER_CONTROL_STEPS)
    return choice, filled


def polish(canonical: Batch, choice: torch.Tensor, power: torch.Tensor, pipeline: str) -> Allocation:
    """The allocation of :func:`polish_association`."""
    return one_hot_allocation(canonical, *polish_association(canonical, choice, power, pipeline))


def network_association(canonical: Batch, scores: LinkOutputs, pipeline: str) -> tuple[torch.Tensor, torch.Tensor]:
    """(association [U], powers [E]) of a one-hot ``pipeline`` from the network's ``scores``:
    :func:`network_choice` at :func:`link_power`, computed in one compiled pass
    (:func:`service.core.problem.compiled_post.network_association_start`, the same bits)."""
    choice, power = network_association_start(canonical, scores.offload, scores.local, scores.power)
    return polish_association(canonical, choice, power, pipeline)


def postprocess(canonical: Batch, scores: LinkOutputs, pipeline: str = DEFAULT_PIPELINE) -> Allocation:
    """Feasible canonical-unit allocation from ``scores`` with the named pipeline.

    - ``paper``: plain softmax heads, repaired only where feasibility demands it;
    - ``kkt``: as paper, but the CPU is split by the closed-form KKT rule;
    - ``associate``: each user's largest-offload option carries the whole task at the
      network's power for that link, scaled up per server until its strongest sender is at
      p_max (never worse: :func:`service.core.problem.fill_server_power`); every other link
      is exactly 0, CPU by KKT;
    - ``full-power``: as associate, but at p_max (the reference recipe of the paper's code);
    - ``improve``: as associate, after ``MOVE_ROUNDS`` rounds (per ``ROUND_USERS`` users)
      of exact improving single-user moves at the network's powers;
    - ``power-control`` (default): as improve, then per-server power control, never worse
      per server than the powers it starts from (:func:`service.core.problem.grouped_power`).
    """
    if pipeline not in PIPELINES:
        raise ValueError(f"unknown pipeline {pipeline!r}; expected one of {PIPELINES}")
    if pipeline in ("paper", "kkt"):
        soft = paper_allocation(canonical, scores)
        cpu = soft.cpu_share if pipeline == "paper" else None
        return make_feasible(canonical, soft.offload, soft.local_offload, soft.power, cpu)
    return one_hot_allocation(canonical, *network_association(canonical, scores, pipeline))


@dataclass(frozen=True)
class Decision:
    """A feasible allocation of a raw-unit batch and, per scenario, the candidate it came
    from: :data:`NETWORK` (the model through its pipeline) or :data:`FLOOR` (the heuristic)."""

    allocation: Allocation
    source: list[str]


def floor_association(canonical: Batch) -> tuple[torch.Tensor, torch.Tensor]:
    """The safety floor's association and powers: every user on its best-SNR option
    (:func:`service.core.problem.best_snr_choice`) at full power. Cheap, deterministic, and
    never starving a user that has a usable option: a lone user on a server is at full power,
    and no choice depends on the model. (Filling each server's power to p_max, the
    ``associate`` step, leaves full powers as they are.) The choice is computed compiled
    (:func:`service.core.problem.compiled_post.compiled_best_snr_choice`, the same bits)."""
    return compiled_best_snr_choice(canonical), canonical.per_link(canonical.p_max)


def floor_allocation(canonical: Batch) -> Allocation:
    """The safety floor in canonical units (:func:`floor_association`), CPU split by KKT."""
    return one_hot_allocation(canonical, *floor_association(canonical))


def safe_association(
    canonical: Batch, choice: torch.Tensor, power: torch.Tensor, pipeline: str
) -> tuple[torch.Tensor, torch.Tensor, list[str]]:
    """(association [U], powers [E], source per scenario): the one-hot answer ``choice`` at
    ``power`` per scenario, unless the floor's exact delay is lower there: then the floor's
    association, polished by the same pipeline's moves (still no worse than the floor).
    Delays are association totals (:func:`association_totals`), one compiled O(E) pass each."""
    floor_choice, floor_power = floor_association(canonical)
    network_total = association_totals(canonical, choice, power)
    floor_total = association_totals(canonical, floor_choice, floor_power)
    use_floor = ~(network_total <= floor_total)
    if not bool(use_floor.any()):
        return choice, power, [NETWORK] * canonical.num_scenarios
    if pipeline in ("improve", "power-control"):
        polished_choice, polished_power = polish_association(canonical, floor_choice, floor_power, pipeline)
        better = association_totals(canonical, polished_choice, polished_power) <= floor_total
        floor_choice, floor_power = _merge_association(
            canonical, better, (polished_choice, polished_power), (floor_choice, floor_power)
        )
    choice, power = _merge_association(canonical, use_floor, (floor_choice, floor_power), (choice, power))
    return choice, power, [FLOOR if flag else NETWORK for flag in use_floor.tolist()]


def _merge_association(
    canonical: Batch,
    take: torch.Tensor,
    first: tuple[torch.Tensor, torch.Tensor],
    second: tuple[torch.Tensor, torch.Tensor],
) -> tuple[torch.Tensor, torch.Tensor]:
    """``first`` (association, powers) in the scenarios where ``take`` [B] is True, ``second`` elsewhere."""
    return (
        torch.where(take[canonical.user_scenario], first[0], second[0]),
        torch.where(take[canonical.link_scenario], first[1], second[1]),
    )


def safe_decision(canonical: Batch, allocation: Allocation, pipeline: str) -> tuple[Allocation, list[str]]:
    """``allocation`` (of the soft ``paper`` or ``kkt`` pipeline) per scenario, unless the
    floor's exact delay is lower there: then the floor's allocation."""
    floor = floor_allocation(canonical)
    network_delay = user_delays(canonical, allocation).mean()
    floor_delay = user_delays(canonical, floor).mean()
    use_floor = ~(network_delay <= floor_delay)
    if not bool(use_floor.any()):
        return allocation, [NETWORK] * canonical.num_scenarios
    return _merge(canonical, use_floor, floor, allocation), [FLOOR if flag else NETWORK for flag in use_floor.tolist()]


def _merge(canonical: Batch, take: torch.Tensor, first: Allocation, second: Allocation) -> Allocation:
    """``first`` in the scenarios where ``take`` [B] is True, ``second`` elsewhere."""
    per_link = take[canonical.link_scenario]
    per_user = take[canonical.user_scenario]
    return Allocation(
        torch.where(per_link, first.offload, second.offload),
        torch.where(per_link, first.power, second.power),
        torch.where(per_link, first.cpu_share, second.cpu_share),
        torch.where(per_user, first.local_offload, second.local_offload),
    )


def decide(
    model: LOGNN,
    batch: Batch,
    pipeline: str = DEFAULT_PIPELINE,
    floor: bool = True,
    stage_done: Callable[[str], None] | None = None,
) -> Decision:
    """Feasible allocation of a raw-unit float64 batch, in the batch's own units; with
    ``floor`` never worse on the exact objective than the safety floor
    (:func:`floor_allocation`). Benchmarks turn the floor off to show what a pipeline alone buys.

    ``stage_done``, when given, is called with the name of each of :data:`DECIDE_STAGES` as
    that stage ends, so ``lognn bench profile`` times this very code; it cannot change the answer.
    """
    done = stage_done or _unobserved
    canonical, scale = normalise(batch)
    done("normalise")
    # inference_mode skips autograd's bookkeeping entirely (0-13% of the forward in
    # lognn bench profile --forward, within its noise); the scores are only read afterwards.
    with torch.inference_mode():
        scores = link_scores(model, canonical)
    done("forward")
    source = [NETWORK] * canonical.num_scenarios
    if pipeline in ONE_HOT_PIPELINES:
        choice, power = network_association(canonical, scores, pipeline)
        if floor:
            choice, power, source = safe_association(canonical, choice, power, pipeline)
        allocation = one_hot_allocation(canonical, choice, power)
    else:
        allocation = postprocess(canonical, scores, pipeline)
        if floor:
            allocation, source = safe_decision(canonical, allocation, pipeline)
    done("post-processing")
    raw_units = denormalise(allocation, scale)
    done("denormalise")
    return Decision(raw_units, source)


def _unobserved(stage: str) -> None:
    """The stage callback of an unobserved :func:`decide`: nothing to record."""


def allocate(model: LOGNN, batch: Batch, pipeline: str = DEFAULT_PIPELINE, floor: bool = True) -> Allocation:
    """Feasible allocation of a raw-unit float64 batch, in the batch's own units (see :func:`decide`)."""
    return decide(model, batch, pipeline, floor).allocation
