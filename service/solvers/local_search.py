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
import statistics
import time
from dataclasses import dataclass
from typing import Sequence

import torch

from service.core.problem import (Allocation, Batch, Scenario, denormalise, evaluate, kkt_cpu_split, normalise,
                             one_hot_association, server_power_control)
from .base import SolverContext, SolverSpec

DEFAULT_TIME_BUDGET_S = 0.3
# Power-control iterations when scoring candidates, and when polishing the final answer.
SEARCH_STEPS = 8
POLISH_STEPS = 40
# Pairs evaluated exactly per swap round, taken in order of their estimated change.
SWAP_CANDIDATES = 32
# Move candidates solved per power-control call, most promising first.
MOVE_CANDIDATES = 512
# A move must lower the canonical objective by this fraction of it: power control is
# iterative, so smaller "gains" are noise and could make the search cycle.
MIN_RELATIVE_GAIN = 1e-9


@dataclass(frozen=True)
class _Cell:
    """One scenario in canonical units (bandwidth 1, cycles per bit 1, p_max 1)."""

    task: torch.Tensor  # [N]
    root: torch.Tensor  # [N] sqrt(task)
    cpu: torch.Tensor  # [M]
    snr: torch.Tensor  # [N, M] h p_max / sigma2 at full power, 0 where there is no link
    present: torch.Tensor  # [N, M] bool

    @classmethod
    def from_canonical(cls, canonical: Batch) -> "_Cell":
        present = canonical.link_mask[0]
        snr = canonical.gain[0] * canonical.p_max[0] / canonical.noise_power[0] * present
        task = canonical.task_size[0]
        return cls(task, task.sqrt(), canonical.cpu[0], snr, present)

    @property
    def num_users(self) -> int:
        return int(self.task.shape[0])

    @property
    def num_servers(self) -> int:
        return int(self.cpu.shape[0])


def _members(association: torch.Tensor, num_servers: int) -> torch.Tensor:
    """[M, K] the users of every server, padded with -1 (K = largest server load)."""
    order = torch.argsort(association, stable=True)
    counts = torch.bincount(association, minlength=num_servers)
    width = max(int(counts.max()), 1)
    offsets = torch.cumsum(counts, 0) - counts
    server = association[order]
    rank = torch.arange(order.shape[0]) - offsets[server]
    members = torch.full((num_servers, width), -1, dtype=torch.long)
    members[server, rank] = order
    return members


def _variants(members: torch.Tensor, group_of: torch.Tensor, without: torch.Tensor,
              added: torch.Tensor) -> torch.Tensor:
    """[P, K+1] the users of server ``group_of[p]``, minus user ``without[p]`` and plus user
    ``added[p]`` (-1: none); -1 pads."""
    slots = torch.cat([members[group_of], added.unsqueeze(-1)], dim=-1)
    return torch.where(slots == without.unsqueeze(-1), torch.full_like(slots, -1), slots)


def _group_delays(cell: _Cell, groups: torch.Tensor, server: torch.Tensor) -> torch.Tensor:
    """[P] transmission delay of user group ``groups[p]`` ([P, K], -1 pads) on server
    ``server[p]`` under power control."""
    real = groups >= 0
    users = groups.clamp(min=0)
    _, delay = server_power_control(cell.task[users] * real, cell.snr[users, server.unsqueeze(-1)] * real, real,
                                    steps=SEARCH_STEPS)
    return delay


class _Search:
    """Association local search state with lazily filled per-server caches (canonical units).

    ``transmission`` [M] is each server's transmission delay under power control. For each
    user, ``removal`` [N] is that delay of its server without it, and ``insertion`` [N, M]
    that of each other server with it added. A cache entry is either exact (solved by
    power control) or a lower bound (up to power control's own accuracy): no user's rate
    beats its interference-free rate, and the others' delays can only grow when a user
    joins. A move's gain computed from the caches is therefore exact or a lower bound, and
    a move whose bound already loses to the best exact move never needs power control.
    ``removal_guess`` and ``insertion_guess`` are rough estimates (equal received power,
    calibrated by each server's own power control) that only decide which candidates are
    solved first.
    """

    def __init__(self, cell: _Cell, association: torch.Tensor) -> None:
        self.cell = cell
        self.association = association.clone()
        num_users, num_servers = cell.num_users, cell.num_servers
        alone = cell.task.unsqueeze(-1) / torch.log2(1 + cell.snr).clamp(min=1e-300)
        self.alone = torch.where(cell.present, alone, torch.full_like(alone, math.inf))
        servers = torch.arange(num_servers)
        self.transmission = _group_delays(cell, _members(self.association, num_servers), servers)
        self.removal = torch.zeros(num_users, dtype=cell.task.dtype)
        self.removal_exact = torch.zeros(num_users, dtype=torch.bool)
        self.insertion = torch.full((num_users, num_servers), math.inf, dtype=cell.task.dtype)
        self.insertion_exact = torch.ones(num_users, num_servers, dtype=torch.bool)
        self._invalidate(servers, torch.arange(num_users))

    def load(self) -> torch.Tensor:
        """[M] sum of sqrt(d_i) over each server's users."""
        return torch.zeros_like(self.cell.cpu).index_add_(0, self.association, self.cell.root)

    def objective(self) -> float:
        return float(self.transmission.sum() + (self.load().square() / self.cell.cpu).sum())

    def _invalidate(self, servers: torch.Tensor, users: torch.Tensor) -> None:
        """Replace every cache entry that depends on ``servers`` or on where ``users`` are by
        its bound, and refresh the guesses that order the candidates."""
        cell, home = self.cell, self.association
        num_servers = cell.num_servers
        touched = torch.zeros(num_servers, dtype=torch.bool)
        touched[servers] = True
        moved = torch.zeros(cell.num_users, dtype=torch.bool)
        moved[users] = True
        size = torch.bincount(home, minlength=num_servers).to(cell.task.dtype)
        bits = torch.zeros_like(cell.cpu).index_add_(0, home, cell.task)
        shared = _equal_power_delay(bits, size)
        alone_home = self.alone.gather(1, home.unsqueeze(-1)).squeeze(-1)
        alone_sum = torch.zeros_like(cell.cpu).index_add_(0, home, alone_home)
        stale = touched[home] | moved
        # Without one of its users, a server of two keeps a lone user at full power and a
        # server of one is empty: for both the bound is the exact cost.
        self.removal = torch.where(stale, (alone_sum[home] - alone_home).clamp(min=0.0), self.removal)
        self.removal_exact = torch.where(stale, size[home] <= 2, self.removal_exact)
        remaining = _equal_power_delay(bits[home] - cell.task, size[home] - 1)
        self.removal_guess = self.transmission[home] * remaining / shared[home].clamp(min=1e-300)
        region = touched.unsqueeze(0) | moved.unsqueeze(-1)
        allowed = cell.present & (home.unsqueeze(-1) != torch.arange(num_servers))
        bound = torch.where(allowed, self.transmission.unsqueeze(0) + self.alone, torch.full_like(self.alone, math.inf))
        self.insertion = torch.where(region, bound, self.insertion)
        # A user joining an empty server sends alone at full power: the bound is exact.
        self.insertion_exact = torch.where(region, ~allowed | (size == 0).unsqueeze(0), self.insertion_exact)
        grown = _equal_power_delay(bits.unsqueeze(0) + cell.task.unsqueeze(-1), (size + 1).unsqueeze(0))
        # Scaled by how much better than equal power the server's own power control does.
        calibration = torch.where(size >= 2, self.transmission / shared.clamp(min=1e-300), torch.ones_like(size))
        self.insertion_guess = torch.maximum(bound, grown * calibration.unsqueeze(0))

    def _solve(self, removals: torch.Tensor, users: torch.Tensor, servers: torch.Tensor) -> None:
        """Make exact the removal costs of ``removals`` and the insertion costs of (users, servers)."""
        none_r = torch.full_like(removals, -1)
        none_i = torch.full_like(users, -1)
        home = self.association
        server = torch.cat([home[removals], servers])
        groups = _variants(_members(home, self.cell.num_servers), server, without=torch.cat([removals, none_i]),
                           added=torch.cat([none_r, users]))
        delay = _group_delays(self.cell, groups, server)
        count = removals.shape[0]
        self.removal[removals] = delay[:count]
        self.removal_exact[removals] = True
        self.insertion[users, servers] = delay[count:]
        self.insertion_exact[users, servers] = True

    def move_gains(self, removal: torch.Tensor | None = None, insertion: torch.Tensor | None = None) -> torch.Tensor:
        """[N, M] change of the objective if user i moved to server j, from the caches (or the
        given ``removal`` [N] and ``insertion`` [N, M] figures): exact where both cache
        entries are, a lower bound otherwise (inf where not allowed)."""
        cell, home = self.cell, self.association
        removal = self.removal if removal is None else removal
        insertion = self.insertion if insertion is None else insertion
        load = self.load()
        root = cell.root
        leave = (removal - self.transmission[home]
                 + ((load[home] - root).square() - load[home].square()) / cell.cpu[home])
        join = (insertion - self.transmission.unsqueeze(0)
                + ((load.unsqueeze(0) + root.unsqueeze(-1)).square() - load.square().unsqueeze(0))
                / cell.cpu.unsqueeze(0))
        return leave.unsqueeze(-1) + join

    def best_moves(self, threshold: float) -> list[tuple[int, int]]:
        """Improving moves on pairwise disjoint servers, the best first; their gains add up.

        Candidates whose bound beats the best exact gain are solved, most promising first
        (by a guessed gain) and at most MOVE_CANDIDATES per power-control call, until none
        is left or, after one call, an improving move is exact; so an empty answer means no
        move improves.
        """
        solved = False
        while True:
            gains = self.move_gains()
            exact = self.removal_exact.unsqueeze(-1) & self.insertion_exact
            exact_gains = gains.masked_fill(~exact, math.inf)
            best = float(exact_gains.min())
            pending = ~exact & (gains < min(threshold, best))
            count = int(pending.sum())
            if count == 0 or (solved and best < threshold):
                break
            guesses = self.move_gains(torch.where(self.removal_exact, self.removal, self.removal_guess),
                                      torch.where(self.insertion_exact, self.insertion, self.insertion_guess))
            flat = torch.topk(guesses.masked_fill(~pending, math.inf).flatten(), min(count, MOVE_CANDIDATES),
                              largest=False).indices
            users, servers = flat // self.cell.num_servers, flat % self.cell.num_servers
            removals = torch.unique(users[~self.removal_exact[users]])
            insert = ~self.insertion_exact[users, servers]
            self._solve(removals, users[insert], servers[insert])
            solved = True
        users, servers = torch.nonzero(exact_gains < threshold, as_tuple=True)
        picked = _disjoint(exact_gains[users, servers], self.association[users], servers, threshold)
        return [(int(users[k]), int(servers[k])) for k in picked]

    def apply_moves(self, moves: list[tuple[int, int]]) -> None:
        servers = []
        for user, server in moves:
            home = int(self.association[user])
            self.transmission[home] = self.removal[user]
            self.transmission[server] = self.insertion[user, server]
            self.association[user] = server
            servers += [home, server]
        self._invalidate(torch.tensor(servers), torch.tensor([user for user, _ in moves]))

    def best_swaps(self, threshold: float) -> list[tuple[int, int, torch.Tensor]]:
        """Improving swaps on pairwise disjoint servers among the most promising pairs, the
        best first: (user, user, the two servers' new transmission delays) each."""
        cell, home = self.cell, self.association
        load = self.load()
        root = cell.root
        other = home.unsqueeze(0).expand(cell.num_users, -1)  # [i, k] = server of user k
        joinable = cell.present.gather(1, other)
        allowed = torch.triu(joinable & joinable.T & (home.unsqueeze(-1) != home.unsqueeze(0)), diagonal=1)
        if not allowed.any():
            return []
        # Estimate from the caches: i leaves and joins k's server, k leaves and joins i's.
        leave = self.removal - self.transmission[home]
        join = self.insertion.gather(1, other) - self.transmission[home].unsqueeze(0)  # [i, k]: i joins k's server
        shift = root.unsqueeze(0) - root.unsqueeze(-1)  # [i, k] = r_k - r_i
        load_home, cpu_home = load[home], cell.cpu[home]
        computing = (((load_home.unsqueeze(-1) + shift).square() - load_home.square().unsqueeze(-1))
                     / cpu_home.unsqueeze(-1)
                     + ((load_home.unsqueeze(0) - shift).square() - load_home.square().unsqueeze(0))
                     / cpu_home.unsqueeze(0))
        estimate = leave.unsqueeze(-1) + leave.unsqueeze(0) + join + join.T + computing
        estimate = estimate.masked_fill(~allowed, math.inf)
        count = min(SWAP_CANDIDATES, int(allowed.sum()))
        flat = torch.topk(estimate.flatten(), count, largest=False).indices
        first, second = flat // cell.num_users, flat % cell.num_users
        here, there = home[first], home[second]
        server = torch.cat([here, there])
        groups = _variants(_members(home, cell.num_servers), server, without=torch.cat([first, second]),
                           added=torch.cat([second, first]))
        delay = _group_delays(cell, groups, server).reshape(2, count)
        change = (delay[0] - self.transmission[here] + delay[1] - self.transmission[there]
                  + computing[first, second])
        picked = _disjoint(change, here, there, threshold)
        return [(int(first[k]), int(second[k]), delay[:, k]) for k in picked]

    def apply_swaps(self, swaps: list[tuple[int, int, torch.Tensor]]) -> None:
        servers, users = [], []
        for first, second, delays in swaps:
            here, there = int(self.association[first]), int(self.association[second])
            self.transmission[here], self.transmission[there] = delays[0], delays[1]
            self.association[first], self.association[second] = there, here
            servers += [here, there]
            users += [first, second]
        self._invalidate(torch.tensor(servers), torch.tensor(users))

    def best_exchanges(self, threshold: float) -> list[tuple[int, int, torch.Tensor]]:
        """Improving exchanges of two servers' whole user groups (one may be empty) on
        pairwise disjoint servers, among the most promising pairs, the best first:
        (server, server, their new transmission delays) each."""
        cell, home = self.cell, self.association
        num_servers = cell.num_servers
        load = self.load()
        missing = torch.zeros(num_servers, num_servers, dtype=cell.task.dtype).index_add_(
            0, home, (~cell.present).to(cell.task.dtype))  # [j, k]: users of j without a link to k
        occupied = torch.bincount(home, minlength=num_servers) > 0
        allowed = torch.triu((missing == 0) & (missing.T == 0)
                             & (occupied.unsqueeze(-1) | occupied.unsqueeze(0)), diagonal=1)
        if not allowed.any():
            return []
        alone = torch.where(cell.present, self.alone, torch.zeros_like(self.alone))
        bound = torch.zeros_like(missing).index_add_(0, home, alone)  # [j, k]: group of j alone on k
        square = load.square()
        computing = (square.unsqueeze(-1) / cell.cpu.unsqueeze(0) + square.unsqueeze(0) / cell.cpu.unsqueeze(-1)
                     - (square / cell.cpu).unsqueeze(-1) - (square / cell.cpu).unsqueeze(0))
        estimate = bound + bound.T - self.transmission.unsqueeze(-1) - self.transmission.unsqueeze(0) + computing
        estimate = estimate.masked_fill(~allowed, math.inf)
        count = min(SWAP_CANDIDATES, int(allowed.sum()))
        flat = torch.topk(estimate.flatten(), count, largest=False).indices
        first, second = flat // num_servers, flat % num_servers
        members = _members(home, num_servers)
        delay = _group_delays(cell, torch.cat([members[second], members[first]]),
                              torch.cat([first, second])).reshape(2, count)  # [0]: on first, [1]: on second
        change = (delay[0] + delay[1] - self.transmission[first] - self.transmission[second]
                  + computing[first, second])
        picked = _disjoint(change, first, second, threshold)
        return [(int(first[k]), int(second[k]), delay[:, k]) for k in picked]

    def apply_exchanges(self, exchanges: list[tuple[int, int, torch.Tensor]]) -> None:
        home = self.association
        servers, moved = [], torch.zeros_like(home, dtype=torch.bool)
        for first, second, delays in exchanges:
            on_first, on_second = home == first, home == second
            home[on_first], home[on_second] = second, first
            self.transmission[first], self.transmission[second] = delays[0], delays[1]
            servers += [first, second]
            moved |= on_first | on_second
        self._invalidate(torch.tensor(servers), torch.nonzero(moved).flatten())


def _equal_power_delay(bits: torch.Tensor, size: torch.Tensor) -> torch.Tensor:
    """Transmission delay of ``size`` users with ``bits`` in all, sharing a band at equal
    received power (each at SINR 1/(n-1), rate log2(n/(n-1))); a guess, used only to
    order candidates. A lone user counts as one bit per second, the rate of two."""
    rate = torch.where(size >= 2, torch.log2(size / (size - 1).clamp(min=1)), torch.ones_like(size))
    return torch.where(size > 0, bits / rate, torch.zeros_like(bits))


def _disjoint(change: torch.Tensor, first_server: torch.Tensor, second_server: torch.Tensor,
              threshold: float) -> list[int]:
    """Indices of the candidates with ``change`` below ``threshold``, best first, skipping
    any that shares a server with one already taken (so their changes add up)."""
    busy: set[int] = set()
    picked = []
    for k in torch.argsort(change, stable=True).tolist():
        if float(change[k]) >= threshold:
            break
        pair = (int(first_server[k]), int(second_server[k]))
        if not busy.intersection(pair):
            busy.update(pair)
            picked.append(k)
    return picked


def polished_power(cell: _Cell, association: torch.Tensor) -> torch.Tensor:
    """[N] each user's power fraction: every server's power control run for POLISH_STEPS.

    Its first SEARCH_STEPS iterates are those the search scored, and the best iterate is
    kept, so it never ends worse than the search believed.
    """
    members = _members(association, cell.num_servers)
    real = members >= 0
    users = members.clamp(min=0)
    servers = torch.arange(cell.num_servers).unsqueeze(-1)
    fraction, _ = server_power_control(cell.task[users] * real, cell.snr[users, servers] * real, real,
                                       steps=POLISH_STEPS)
    power = torch.zeros_like(cell.task)
    power[members[real]] = fraction[real]
    return power


def greedy_association(cell: _Cell, seed: int) -> torch.Tensor:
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


def search_association(cell: _Cell, association: torch.Tensor, deadline: float | None,
                       max_rounds: int | None) -> torch.Tensor:
    """[N] the association after moves, then swaps when no move improves, then group
    exchanges when no swap improves, until none improves (a local optimum).

    With a ``deadline`` it starts no round that would, judging by the last round, end after
    the deadline minus the time the final power polish will take (about the time the first
    evaluation of all servers took, scaled by POLISH_STEPS / SEARCH_STEPS).
    """
    started = time.perf_counter()
    search = _Search(cell, association)
    reserve = (time.perf_counter() - started) * POLISH_STEPS / SEARCH_STEPS
    last_round = 0.0
    rounds = 0
    while max_rounds is None or rounds < max_rounds:
        round_started = time.perf_counter()
        if deadline is not None and round_started + last_round + reserve > deadline:
            break
        threshold = -MIN_RELATIVE_GAIN * abs(search.objective())
        left = None if max_rounds is None else max_rounds - rounds
        if moves := search.best_moves(threshold)[:left]:
            search.apply_moves(moves)
        elif moves := search.best_swaps(threshold)[:left]:
            search.apply_swaps(moves)
        elif moves := search.best_exchanges(threshold)[:left]:
            search.apply_exchanges(moves)
        else:
            break
        rounds += len(moves)
        last_round = time.perf_counter() - round_started
    return search.association


def local_search(scenario: Scenario, *, time_budget_s: float | None = DEFAULT_TIME_BUDGET_S, seed: int = 0,
                 initial_association: torch.Tensor | None = None, max_rounds: int | None = None) -> Allocation:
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
    cell = _Cell.from_canonical(canonical)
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


def _checked_association(cell: _Cell, association: torch.Tensor) -> torch.Tensor:
    association = torch.as_tensor(association, dtype=torch.long).reshape(-1)
    valid = association.shape[0] == cell.num_users and bool(
        ((association >= 0) & (association < cell.num_servers)).all())
    if not valid or not bool(cell.present[torch.arange(cell.num_users), association].all()):
        raise ValueError("initial_association must give every user a server it has a link to")
    return association


def _solve(scenario: Scenario, context: SolverContext) -> Allocation:
    budget = DEFAULT_TIME_BUDGET_S if context.time_budget_s is None else context.time_budget_s
    return local_search(scenario, time_budget_s=budget, seed=context.seed)


SPEC = SolverSpec("local-search", _solve, needs_model=False,
                  description="association local search with per-server power control and the KKT CPU split")


def multi_start(scenario: Scenario, *, restarts: int = 8, time_budget_s: float | None = 10 * DEFAULT_TIME_BUDGET_S,
                seed: int = 0) -> Allocation:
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
