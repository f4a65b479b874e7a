"""``local-search``: the classical solver built on the structure of SPEC section 1.

Some optimum sends every task whole to one server, and once the association is fixed the
servers decouple: each needs only its own power control, and the CPU split has a closed
form. So the search is over associations alone, in canonical units (problem.normalise),
with the exact objective split per server,

    cost_j = T_j(S_j) + c (sum_{i in S_j} sqrt(d_i))^2 / f_j,

where T_j is the transmission delay of server j's users S_j under per-server power
control (problem.server_power_control). A move touches only two servers, so every
candidate is scored from cached per-server figures:

- start: users in decreasing task size (a seeded random order for seeds other than 0)
  each join the server whose estimated cost rises least;
- single-user moves: the transmission delay of every server without each of its users,
  and with each other user added, is cached -- exactly, or as the interference-free lower
  bound until a candidate needs it -- so all N x M moves are scored in one tensor
  expression; the best moves on pairwise disjoint servers are applied together, and only
  the cache entries of the touched servers are reset;
- pair swaps, when no move improves, and whole-group exchanges between two servers, when
  no swap improves: every pair's change is estimated from the caches, the most promising
  ones are evaluated exactly, and the improving ones on disjoint servers are applied;
- it stops at a local optimum, after ``max_rounds`` moves, or before a round that would
  overrun the time budget; the powers are then polished and the CPU split by KKT
  (problem.kkt_cpu_split).

Every step is deterministic, so a seed fixes the answer whenever the search ends before
its time budget does. docs/SOLVERS.md has the details and measured figures.
"""

from __future__ import annotations

import math
import time

import torch

from service.core.problem import (
    Allocation,
    Scenario,
    denormalise,
    evaluate,
    kkt_cpu_split,
    normalise,
    one_hot_association,
    server_power_control,
)

from .association_search import SEARCH_STEPS, CanonicalCell, Search, members_of
from .base import SolverContext, SolverSpec

DEFAULT_TIME_BUDGET_S = 0.3
# Power-control iterations when polishing the final answer.
POLISH_STEPS = 40
# A move must lower the canonical objective by this fraction of it: power control is
# iterative, so smaller "improvements" are noise and could make the search cycle.
MIN_RELATIVE_IMPROVEMENT = 1e-9


def polished_power(cell: CanonicalCell, association: torch.Tensor) -> torch.Tensor:
    """[N] each user's power fraction: every server's power control run for POLISH_STEPS.

    Its first SEARCH_STEPS iterates are those the search scored, and the best iterate is
    kept, so it never ends worse than the search believed.
    """
    members = members_of(association, cell.num_servers)
    real = members >= 0
    users = members.clamp(min=0)
    servers = torch.arange(cell.num_servers).unsqueeze(-1)
    fraction, _ = server_power_control(
        cell.task[users] * real, cell.snr[users, servers] * real, real, steps=POLISH_STEPS
    )
    power = torch.zeros_like(cell.task)
    power[members[real]] = fraction[real]
    return power


def greedy_association(cell: CanonicalCell, seed: int) -> torch.Tensor:
    """[N] start: each user, largest task first (a seeded random order unless seed is 0),
    joins the server whose estimated cost rises least.

    The computing change is exact; the transmission change is estimated with every member
    of a shared server received at equal power, i.e. each at SINR 1/(n-1) among n users,
    and a lone user at its full-power SNR.
    """
    if seed == 0:
        order = torch.argsort(cell.task, descending=True, stable=True)
    else:
        order = torch.randperm(cell.num_users, generator=torch.Generator().manual_seed(seed))
    num_servers = cell.num_servers
    association = torch.zeros(cell.num_users, dtype=torch.long)
    count = torch.zeros(num_servers, dtype=cell.task.dtype)
    bits = torch.zeros_like(count)
    load = torch.zeros_like(count)
    estimate = torch.zeros_like(count)
    for user in order.tolist():
        task, root, snr = cell.task[user], cell.root[user], cell.snr[user]
        alone = task / torch.log2(1 + snr.clamp(min=1e-300))
        shared = (bits + task) / torch.log2(1 + 1 / count.clamp(min=1))
        joined = torch.where(count == 0, alone, shared)
        rise = joined - estimate + ((load + root).square() - load.square()) / cell.cpu
        server = int(torch.argmin(rise.masked_fill(~cell.present[user], math.inf)))
        association[user] = server
        count[server] += 1
        bits[server] += task
        load[server] += root
        estimate[server] = joined[server]
    return association


def search_association(
    cell: CanonicalCell, association: torch.Tensor, deadline: float | None, max_rounds: int | None
) -> torch.Tensor:
    """[N] the association after moves, then swaps when no move improves, then group
    exchanges when no swap improves, until none improves (a local optimum).

    With a ``deadline`` it starts no round that would, judging by the last round, end after
    the deadline minus the time the final power polish will take (about the time the first
    evaluation of all servers took, scaled by POLISH_STEPS / SEARCH_STEPS).
    """
    started = time.perf_counter()
    search = Search(cell, association)
    reserve = (time.perf_counter() - started) * POLISH_STEPS / SEARCH_STEPS
    last_round = 0.0
    rounds = 0
    while max_rounds is None or rounds < max_rounds:
        round_started = time.perf_counter()
        if deadline is not None and round_started + last_round + reserve > deadline:
            break
        threshold = -MIN_RELATIVE_IMPROVEMENT * abs(search.objective())
        left = None if max_rounds is None else max_rounds - rounds
        applied = _apply_best(search, threshold, left)
        if not applied:
            break
        rounds += applied
        last_round = time.perf_counter() - round_started
    return search.association


def _apply_best(search: Search, threshold: float, left: int | None) -> int:
    """Apply the best improving moves, else swaps, else group exchanges; the number applied."""
    if moves := search.best_moves(threshold)[:left]:
        search.apply_moves(moves)
        return len(moves)
    if swaps := search.best_swaps(threshold)[:left]:
        search.apply_swaps(swaps)
        return len(swaps)
    if exchanges := search.best_exchanges(threshold)[:left]:
        search.apply_exchanges(exchanges)
        return len(exchanges)
    return 0


def local_search(
    scenario: Scenario,
    *,
    time_budget_s: float | None = DEFAULT_TIME_BUDGET_S,
    seed: int = 0,
    initial_association: torch.Tensor | None = None,
    max_rounds: int | None = None,
) -> Allocation:
    """Exactly feasible allocation of ``scenario`` (in its own units) by association local search.

    ``initial_association`` [N] (server index per user, on present links) replaces the
    greedy start; ``seed`` picks the greedy start's order (0: largest task first).
    ``time_budget_s`` bounds the search rounds (None: until a local optimum); the start and
    the final power polish always run. ``max_rounds`` bounds the number of moves, swaps
    and exchanges.
    """
    started = time.perf_counter()
    batch = scenario.as_batch()
    canonical, scale = normalise(batch)
    cell = CanonicalCell.from_canonical(canonical)
    if initial_association is None:
        association = greedy_association(cell, seed)
    else:
        association = _checked_association(cell, initial_association)
    deadline = None if time_budget_s is None else started + time_budget_s
    if deadline is None or time.perf_counter() < deadline:
        association = search_association(cell, association, deadline, max_rounds)
    offload = one_hot_association(canonical, association.unsqueeze(0))
    power = offload * polished_power(cell, association).reshape(1, -1, 1)
    allocation = Allocation(offload, power, kkt_cpu_split(canonical, offload))
    return denormalise(allocation, scale).scenario(batch, 0)


def _checked_association(cell: CanonicalCell, association: torch.Tensor) -> torch.Tensor:
    association = torch.as_tensor(association, dtype=torch.long).reshape(-1)
    valid = association.shape[0] == cell.num_users and bool(
        ((association >= 0) & (association < cell.num_servers)).all()
    )
    if not valid or not bool(cell.present[torch.arange(cell.num_users), association].all()):
        raise ValueError("initial_association must give every user a server it has a link to")
    return association


def _solve(scenario: Scenario, context: SolverContext) -> Allocation:
    budget = DEFAULT_TIME_BUDGET_S if context.time_budget_s is None else context.time_budget_s
    return local_search(scenario, time_budget_s=budget, seed=context.seed)


SPEC = SolverSpec(
    "local-search",
    _solve,
    needs_model=False,
    description="association local search with per-server power control and the KKT CPU split",
)


def multi_start(
    scenario: Scenario, *, restarts: int = 8, time_budget_s: float | None = 10 * DEFAULT_TIME_BUDGET_S, seed: int = 0
) -> Allocation:
    """The long reference run of the local search: the default run, then ``restarts - 1``
    runs each started from the best answer so far with a seeded random tenth of the users
    (at least two) moved to random servers they link to; the budget is shared equally and
    the best answer by exact mean delay wins."""
    generator = torch.Generator().manual_seed(seed)
    share = None if time_budget_s is None else time_budget_s / restarts
    best = local_search(scenario, time_budget_s=share, seed=seed)
    best_delay = evaluate(scenario, best).mean
    present = scenario.gain > 0
    kicked = max(2, scenario.num_users // 10)
    for _ in range(restarts - 1):
        association = best.offload.argmax(-1)
        users = torch.randperm(scenario.num_users, generator=generator)[:kicked]
        choice = (torch.rand(present.shape, generator=generator, dtype=torch.float64) * present).argmax(-1)
        association[users] = choice[users]
        candidate = local_search(scenario, time_budget_s=share, initial_association=association)
        delay = evaluate(scenario, candidate).mean
        if delay < best_delay:
            best, best_delay = candidate, delay
    return best
