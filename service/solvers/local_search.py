"""``local-search``: the classical solver built on the structure of the problem
(docs/API.md, "The model").

Some optimum sends every task whole to one server (or to the device), and once the
association is fixed the servers decouple: each needs only its own power control, and the
CPU split has a closed form. So the search is over associations alone, in canonical units
(problem.normalise), with the exact objective split per server,

    cost_j = T_j(S_j) + c (sum_{i in S_j} sqrt(d_i))^2 / f_j,

where T_j is the transmission delay of server j's users S_j under per-server power
control (problem.server_power_control). **Local computing** is one more server per user
with a local CPU: a private server that only its owner links to, with T_j = 0 and
f_j = f_i^loc, so its cost is exactly c d_i / f_i^loc (see
:mod:`service.solvers.association_search`). A move touches only two servers, so every
candidate is scored from cached per-server figures:

- start: users in decreasing task size (a seeded random order for seeds other than 0)
  each join the server (or their own CPU) whose estimated cost rises least;
- single-user moves: the transmission delay of every server without each of its users,
  and with each other user added, is cached -- exactly, or as the interference-free lower
  bound until a candidate needs it -- so all N x M' moves are scored in one tensor
  expression; the best moves on pairwise disjoint servers are applied together, and only
  the cache entries of the touched servers are reset;
- pair swaps, when no move improves; displacements (one user goes local, another takes
  its server), when no swap improves; whole-group exchanges between two real servers, when
  no displacement improves: every pair's change is estimated from the caches, the most
  promising ones are evaluated exactly, and the improving ones on disjoint servers are
  applied;
- it stops at a local optimum, after ``max_rounds`` moves, or before a round that would
  overrun the time budget; the powers are then polished and the CPU split by KKT
  (problem.kkt_cpu_split). From a given start, the answer is compared exactly with that
  start (at full power, KKT CPU) and the better one is returned, so it is never worse.

Every step is deterministic, so a seed fixes the answer whenever the search ends before
its time budget does. docs/SOLVERS.md has the details and measured figures.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence

import torch

from service.core.postprocess import Scorer
from service.core.problem import (
    LOCAL,
    Allocation,
    Batch,
    Scale,
    Scenario,
    allocation_from_choice,
    best_snr_choice,
    denormalise,
    evaluate,
    kkt_cpu_split,
    normalise,
    one_hot,
)
from service.core.problem.physics import equal_power_rate
from service.core.problem.segment import segment_argmax, segment_sum

from .association_search import SEARCH_STEPS, CanonicalCell, Search, member_power
from .base import SolverAnswer, SolveRequest, SolverSpec

DEFAULT_TIME_BUDGET_S = 0.3
# Power-control iterations when polishing the final answer.
POLISH_STEPS = 40
# Under a time budget the greedy start gets this share of it, and checks the clock this often.
START_SHARE = 0.5
DEADLINE_CHECK_EVERY = 16
# A move must lower the canonical objective by this fraction of it: power control is
# iterative, so smaller "improvements" are noise and could make the search cycle.
MIN_RELATIVE_IMPROVEMENT = 1e-9


def choice_from_servers(scenario: Scenario, servers: Sequence[int | None] | torch.Tensor) -> torch.Tensor:
    """[N] int64 choice (a link index into ``scenario``'s links, or LOCAL) from a warm start
    that names SERVERS: ``servers[i]`` is user i's server index in the previous slot, -1
    (LOCAL) when it computed on its device, or None when there is no preference.

    This is how a previous slot's association (``"warm_start"`` of docs/API.md, ids already
    mapped to indices) becomes a start for :func:`local_search`. A user keeps the named
    option when it still exists: a link from it to that server, or a local CPU for -1. Every
    other user (None, an unknown index, a server it has no link to, -1 without a local CPU)
    is ignored and gets the default choice of :func:`problem.best_snr_choice`: its strongest
    link, or its own CPU when that beats the strongest link's lone-user delay.
    ``servers`` must have one entry per user.
    """
    users, num_servers = scenario.num_users, scenario.num_servers
    if len(servers) != users:
        raise ValueError(f"a warm start needs one entry per user: got {len(servers)} for {users} users")
    if isinstance(servers, torch.Tensor):
        named = servers.to(torch.int64).reshape(-1)
    else:
        named = torch.tensor([-2 if s is None else int(s) for s in servers], dtype=torch.int64)
    choice = best_snr_choice(scenario.as_batch())
    if scenario.num_links:
        # Links are sorted by (user, server) without repeats, so their keys are sorted.
        width = max(num_servers, 1)
        keys = scenario.link_user * width + scenario.link_server
        wanted = torch.arange(users) * width + named.clamp(min=0)
        position = torch.searchsorted(keys, wanted).clamp(max=scenario.num_links - 1)
        linked = (named >= 0) & (named < num_servers) & (keys[position] == wanted)
        choice = torch.where(linked, position, choice)
    local = (named == LOCAL) & (scenario.local_cpu > 0)
    return torch.where(local, LOCAL, choice)


def choice_of(scenario: Scenario, allocation: Allocation) -> torch.Tensor:
    """[N] the choice an allocation makes: each user's largest-offload link, or LOCAL when
    its local share is at least as large (or it has no link)."""
    users = scenario.num_users
    offload = allocation.offload.to(torch.float64)
    best = segment_argmax(offload, scenario.link_user, users)
    # A user without links (best = -1) reads the -1 appended past the last link, so a cell
    # without any link indexes a non-empty tensor too.
    padded = torch.cat([offload, offload.new_full((1,), -1.0)])
    link_share = padded[torch.where(best >= 0, best, offload.shape[0])]
    local = (allocation.local_offload.to(torch.float64) >= link_share) & (scenario.local_cpu > 0)
    return torch.where(local | (best < 0), LOCAL, best)


def _checked_choice(scenario: Scenario, choice: torch.Tensor | Sequence[int]) -> torch.Tensor:
    """``choice`` as an int64 [N] tensor; ValueError unless every user names one of its own
    links or, with a local CPU, LOCAL."""
    choice = torch.as_tensor(choice, dtype=torch.int64).reshape(-1)
    users = scenario.num_users
    if choice.shape[0] != users:
        raise ValueError(f"initial_choice has {choice.shape[0]} entries for {users} users")
    local = choice == LOCAL
    on_link = (choice >= 0) & (choice < scenario.num_links)
    owner = scenario.link_user[choice[on_link]]
    valid = bool((local | on_link).all()) and bool((owner == torch.nonzero(on_link).reshape(-1)).all())
    if not valid:
        raise ValueError("initial_choice must give every user one of its own links or LOCAL")
    if not bool((scenario.local_cpu[local] > 0).all()):
        raise ValueError("initial_choice puts a user without a local CPU on LOCAL")
    return choice


def greedy_association(
    cell: CanonicalCell, seed: int, fixed: torch.Tensor | None = None, deadline: float | None = None
) -> torch.Tensor:
    """[N] start: each user, largest task first (a seeded random order unless seed is 0),
    joins the server whose estimated cost rises least (its private server included).

    Users with ``fixed[i] >= 0`` ([N], columns of ``cell``) are placed there first; only the
    others are placed greedily. The computing change is exact; the transmission change is
    estimated with every member of a shared server received at equal power, i.e. each at
    SINR 1/(n-1) among n users, and a lone user at its full-power SNR (0 on a private server).
    Past ``deadline`` (a ``time.perf_counter`` value) the users not yet placed go, all at once,
    to the option that would cost them least alone (:func:`lone_best`).
    """
    if seed == 0:
        order = torch.argsort(cell.task, descending=True, stable=True)
    else:
        order = torch.randperm(cell.num_users, generator=torch.Generator().manual_seed(seed))
    num_servers = cell.num_servers
    association = torch.full((cell.num_users,), -1, dtype=torch.long)
    count = torch.zeros(num_servers, dtype=cell.task.dtype)
    bits = torch.zeros_like(count)
    load = torch.zeros_like(count)
    estimate = torch.zeros_like(count)
    if fixed is not None:
        placed = torch.nonzero(fixed >= 0).reshape(-1)
        home = fixed[placed]
        association[placed] = home
        count.index_add_(0, home, torch.ones_like(cell.task[placed]))
        bits.index_add_(0, home, cell.task[placed])
        load.index_add_(0, home, cell.root[placed])
        lone = segment_sum(cell.alone[placed, home], home, num_servers)
        shared = bits / equal_power_rate(count)
        estimate = torch.where(count == 1, lone, torch.where(count > 1, shared, 0.0))
        order = order[association[order] < 0]
    for position, user in enumerate(order.tolist()):
        if deadline is not None and position % DEADLINE_CHECK_EVERY == 0 and time.perf_counter() > deadline:
            rest = order[position:]
            association[rest] = lone_best(cell, rest)
            break
        task, root = cell.task[user], cell.root[user]
        shared = (bits + task) / equal_power_rate(count + 1)
        joined = torch.where(count == 0, cell.alone[user], shared)
        rise = joined - estimate + ((load + root).square() - load.square()) / cell.cpu
        server = int(torch.argmin(rise.masked_fill(~cell.present[user], math.inf)))
        association[user] = server
        count[server] += 1
        bits[server] += task
        load[server] += root
        estimate[server] = joined[server]
    return association


def lone_best(cell: CanonicalCell, users: torch.Tensor) -> torch.Tensor:
    """[U] each of ``users``' options (columns of ``cell``) with the least delay if it were
    alone there: full-power transmission plus the server's whole CPU."""
    cost = cell.alone[users] + cell.task[users].unsqueeze(-1) / cell.cpu
    return torch.argmin(cost.masked_fill(~cell.present[users], math.inf), dim=-1)


def search_association(
    cell: CanonicalCell, association: torch.Tensor, deadline: float | None, max_rounds: int | None
) -> torch.Tensor:
    """[N] the association after moves, then swaps when no move improves, displacements when
    no swap improves and group exchanges when no displacement improves, until none improves
    (a local optimum).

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
    """Apply the best improving moves, else swaps, else displacements (one user to its own
    CPU, another onto its server), else group exchanges; the number applied."""
    if moves := search.best_moves(threshold)[:left]:
        search.apply_moves(moves)
        return len(moves)
    if swaps := search.best_swaps(threshold)[:left]:
        search.apply_swaps(swaps)
        return len(swaps)
    if displacements := search.best_displacements(threshold)[:left]:
        search.apply_displacements(displacements)
        return len(displacements)
    if exchanges := search.best_exchanges(threshold)[:left]:
        search.apply_exchanges(exchanges)
        return len(exchanges)
    return 0


def _polished(
    canonical: Batch, scale: Scale, cell: CanonicalCell, association: torch.Tensor, steps: int = POLISH_STEPS
) -> Allocation:
    """The allocation of ``association`` in the scenario's own units: every real server's
    power control run for ``steps`` (POLISH_STEPS; its first SEARCH_STEPS iterates are those
    the search scored, and the best iterate is kept, so it never ends worse than the search
    believed), the CPU split by KKT, local users on their device."""
    choice = cell.choice(association)
    offload, local = one_hot(canonical, choice)
    power = offload * member_power(cell, association, steps)[canonical.link_user]
    return denormalise(Allocation(offload, power, kkt_cpu_split(canonical, offload), local), scale)


def local_search(
    scenario: Scenario,
    *,
    time_budget_s: float | None = DEFAULT_TIME_BUDGET_S,
    seed: int = 0,
    initial_choice: torch.Tensor | Sequence[int] | None = None,
    warm_start: Sequence[int | None] | torch.Tensor | None = None,
    max_rounds: int | None = None,
) -> Allocation:
    """Exactly feasible allocation of ``scenario`` (in its own units) by association local search.

    ``initial_choice`` [N] (per user a link index into ``scenario``'s links, or LOCAL; see
    :func:`choice_of`) replaces the greedy start; ``warm_start`` does the same from server
    indices (see :func:`choice_from_servers`; ignored when ``initial_choice`` is given). A
    start is repaired only where the canonical cell lost the option it names (a link or
    local CPU too weak for float64, see problem.normalise): those users are placed greedily.
    From a given start the answer is compared exactly with the start (at full power, the
    CPU split by KKT: problem.allocation_from_choice) and is never worse. ``seed`` picks the
    greedy start's order (0: largest task first). ``time_budget_s`` bounds the whole call
    (None: search until a local optimum): the greedy start gets half of it (users it has not
    placed by then take their best lone option), the search rounds what is left minus the
    polish; when a greedy start alone used up the budget, the power polish is cut to one step.
    ``max_rounds`` bounds the number of moves, swaps, displacements and exchanges.
    """
    started = time.perf_counter()
    if scenario.num_users == 0:
        empty = torch.zeros(scenario.num_links, dtype=torch.float64)
        return Allocation(empty, empty.clone(), empty.clone(), torch.zeros(0, dtype=torch.float64))
    if initial_choice is None and warm_start is not None:
        initial_choice = choice_from_servers(scenario, warm_start)
    start_choice = None if initial_choice is None else _checked_choice(scenario, initial_choice)
    batch = scenario.as_batch()
    canonical, scale = normalise(batch)
    cell = CanonicalCell.from_canonical(canonical)
    fixed = None
    if start_choice is not None:
        # One -1 past the last link, where LOCAL choices read, so a cell without links works too.
        to_canonical = torch.full((scenario.num_links + 1,), -1, dtype=torch.int64)
        to_canonical[scale.link_index] = torch.arange(canonical.num_links)
        mapped = torch.where(
            start_choice == LOCAL, LOCAL, to_canonical[torch.where(start_choice >= 0, start_choice, scenario.num_links)]
        )
        dropped = (start_choice != LOCAL) & (mapped < 0)
        fixed = cell.association(mapped, canonical.link_server)
        fixed = torch.where(dropped, -1, fixed)
    deadline = None if time_budget_s is None else started + time_budget_s
    start_deadline = None if time_budget_s is None else started + START_SHARE * time_budget_s
    association = greedy_association(cell, seed, fixed, start_deadline)
    polish_steps = POLISH_STEPS
    if deadline is None or time.perf_counter() < deadline:
        association = search_association(cell, association, deadline, max_rounds)
    elif start_choice is None:
        # A cold start on a cell too large for the budget: the best so far is the start at
        # about full power. From a given start the polish runs whole, so the answer is never
        # worse than the polished answer that start came from.
        polish_steps = 1
    best = _polished(canonical, scale, cell, association, polish_steps)
    if start_choice is None:
        return best
    # Every applied step lowered the search's figures, and the polish starts from full power
    # among its starts, so the answer can only lose to the start by rounding (or where the
    # start named an option the canonical cell dropped): the exact comparison settles it.
    return _best_of(scenario, [best, allocation_from_choice(batch, start_choice)])


def _best_of(scenario: Scenario, allocations: list[Allocation]) -> Allocation:
    """The allocation with the least exact total delay (the first among equals)."""
    best, best_total = allocations[0], evaluate(scenario, allocations[0]).total
    for allocation in allocations[1:]:
        total = evaluate(scenario, allocation).total
        if total < best_total or (math.isnan(best_total) and not math.isnan(total)):
            best, best_total = allocation, total
    return best


def _solve(request: SolveRequest, model: Scorer | None = None) -> SolverAnswer:
    budget = DEFAULT_TIME_BUDGET_S if request.time_budget_s is None else request.time_budget_s
    answer = local_search(request.scenario, time_budget_s=budget, seed=request.seed, warm_start=request.warm_start)
    return SolverAnswer(answer)


SPEC = SolverSpec(
    "local-search",
    _solve,
    needs_model=False,
    iterative=True,
    normalises=True,
    description="association local search (local computing included) with per-server power control and the KKT "
    "CPU split",
)


def _random_choice(scenario: Scenario, generator: torch.Generator) -> torch.Tensor:
    """[N] a uniformly random option per user among its links and, with a local CPU, LOCAL."""
    users = scenario.num_users
    score = torch.rand(scenario.num_links, generator=generator, dtype=torch.float64)
    local_score = torch.rand(users, generator=generator, dtype=torch.float64)
    best = segment_argmax(score, scenario.link_user, users)
    # Uniform over the k + 1 options: local wins with probability 1 / (k + 1).
    links = torch.bincount(scenario.link_user, minlength=users).to(torch.float64)
    local = (scenario.local_cpu > 0) & ((local_score * (links + 1) < 1.0) | (best < 0))
    return torch.where(local, LOCAL, best)


def multi_start(
    scenario: Scenario, *, restarts: int = 8, time_budget_s: float | None = 10 * DEFAULT_TIME_BUDGET_S, seed: int = 0
) -> Allocation:
    """The long reference run of the local search: the default run, then ``restarts - 1``
    runs each started from the best answer so far with a seeded random tenth of the users
    (at least two) moved to random options (links or their own CPU); the budget is shared
    equally and the best answer by exact mean delay wins."""
    generator = torch.Generator().manual_seed(seed)
    share = None if time_budget_s is None else time_budget_s / restarts
    best = local_search(scenario, time_budget_s=share, seed=seed)
    best_delay = evaluate(scenario, best).mean
    kicked = max(2, scenario.num_users // 10)
    for _ in range(restarts - 1):
        choice = choice_of(scenario, best)
        users = torch.randperm(scenario.num_users, generator=generator)[:kicked]
        choice[users] = _random_choice(scenario, generator)[users]
        candidate = local_search(scenario, time_budget_s=share, initial_choice=choice)
        delay = evaluate(scenario, candidate).mean
        if delay < best_delay:
            best, best_delay = candidate, delay
    return best
