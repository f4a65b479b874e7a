"""The improving-move rounds of :func:`.moves.improve`, compiled (numba) for the CPU, and the
association totals of the safety floor.

The same search in torch tensor operations, ``improve_vectorised`` of the test oracle
``tests/service/core/problem/move_oracle.py`` (the production code until this kernel
replaced it), issues about 2000 tensor operations per round: at the sizes served, that
per-operation overhead, not the arithmetic, is its cost (3 ms a round at 90 x 30 dense,
12 ms at 48k links). This kernel does the same arithmetic in one compiled pass per round, in
the same order and with the same precision safeguards, so it returns the same association
up to float noise in exact ties (the oracle's names below):

- a member's interference is the sum of the *other* members' received powers, the
  server's loudest member split off (:func:`.power.exclusive_sum`); leaving re-prices the
  other members with the pair (leaver, member) removed, the two loudest split off
  (``_sum_without_pair``), so no loud member is ever subtracted from a total;
- the same deltas (``move_table``): leave + join per link, leave + local cost per user,
  NaN (inf - inf) read as +inf;
- the same selection (``_disjoint_improving_moves``): up to SELECTION_PASSES passes, each
  accepting the proposals that are the best (ties: lowest user) on every server they touch,
  among the free users' best moves to untouched servers.

Every transmission delay goes through :func:`_scaled_bits` and :func:`_scaled_delay`, the
numba mirrors of :mod:`.physics`. Cost per round: O(U + S + E + sum_j load_j^2 +
sum_e load(server(e))), as the torch version. The first call compiles (about 2 s, cached on
disk in ``__pycache__`` when writable).
"""

from __future__ import annotations

import math

import numba
import numpy as np
import torch

from .physics import LN2
from .types import Batch

# error_model "numpy": x / 0 is inf or NaN as in torch (the deltas rely on it), not an exception.
_kernel = numba.njit(cache=True, error_model="numpy", nogil=True)


@_kernel
def _scaled_bits(task, bandwidth):
    """d ln2 / b: :func:`.physics.scaled_bits`, in the same float order."""
    return task * LN2 / bandwidth


@_kernel
def _scaled_delay(bits, sinr):
    """bits / ln(1 + SINR), +inf at SINR 0: :func:`.physics.scaled_delay`, in the same float order."""
    return bits / math.log1p(sinr)


@_kernel
def _members(choice, link_user, link_server, gain, power, task, link_scenario, bandwidth, noise_power, num_servers):
    """Members of every server in CSR form (user order within a server) and their figures."""
    load = np.zeros(num_servers, np.int64)
    for user in range(choice.shape[0]):
        if choice[user] >= 0:
            load[link_server[choice[user]]] += 1
    start = np.zeros(num_servers + 1, np.int64)
    for server in range(num_servers):
        start[server + 1] = start[server] + load[server]
    count = start[num_servers]
    fill = start[:num_servers].copy()
    member_user = np.empty(count, np.int64)
    for user in range(choice.shape[0]):
        if choice[user] >= 0:
            server = link_server[choice[user]]
            member_user[fill[server]] = user
            fill[server] += 1
    received = np.empty(count, np.float64)
    bits = np.empty(count, np.float64)
    noise = np.empty(count, np.float64)
    for k in range(count):
        link = choice[member_user[k]]
        received[k] = power[link] * gain[link]
        scenario = link_scenario[link]
        bits[k] = _scaled_bits(task[link_user[link]], bandwidth[scenario])
        noise[k] = noise_power[scenario]
    return start, member_user, received, bits, noise


@_kernel
def _top_two(received, begin, end):
    """Indices of the largest and second largest of received[begin:end] (lowest index on
    ties; -1 where there is none)."""
    top = -1
    for k in range(begin, end):
        if top < 0 or received[k] > received[top]:
            top = k
    runner = -1
    for k in range(begin, end):
        if k != top and (runner < 0 or received[k] > received[runner]):
            runner = k
    return top, runner


@_kernel
def _move_table(
    choice,
    link_user,
    link_server,
    gain,
    power,
    task,
    local_cpu,
    cpu,
    user_scenario,
    server_scenario,
    link_scenario,
    bandwidth,
    noise_power,
    cycles_per_bit,
    num_scenarios,
    dirty,
    leave,
    join,
):
    """(link_delta [E], local_delta [U], total [B]) of the oracle's ``move_table``.

    Only the servers marked ``dirty`` [S] changed since ``leave`` [U] and ``join`` [E] were
    last computed: a user's leave delta depends only on its home server's members, a link's
    join delta only on its server's, so only those are re-priced (all of them in a round's
    first call, few in the last rounds); the sums that combine them are O(U + E)."""
    users, servers, links = choice.shape[0], cpu.shape[0], gain.shape[0]
    start, member_user, received, bits, noise = _members(
        choice, link_user, link_server, gain, power, task, link_scenario, bandwidth, noise_power, servers
    )
    count = member_user.shape[0]
    interference = np.empty(count, np.float64)
    transmission = np.empty(count, np.float64)
    root = np.empty(count, np.float64)
    root_sum = np.zeros(servers, np.float64)
    band_total = np.zeros(servers, np.float64)
    tops = np.empty(servers, np.int64)
    runners = np.empty(servers, np.int64)
    rests = np.zeros(servers, np.float64)
    for server in range(servers):
        begin, end = start[server], start[server + 1]
        top, runner = _top_two(received, begin, end)
        tops[server], runners[server] = top, runner
        rest_without_top = 0.0
        for k in range(begin, end):
            band_total[server] += received[k]
            root[k] = math.sqrt(task[member_user[k]])
            root_sum[server] += root[k]
            if k != top:
                rest_without_top += received[k]
            if k != top and k != runner:
                rests[server] += received[k]
        for k in range(begin, end):
            if k == top:
                interference[k] = rest_without_top
            else:
                interference[k] = received[top] + max(rest_without_top - received[k], 0.0)
            transmission[k] = _scaled_delay(bits[k], received[k] / (interference[k] + noise[k]))

    local_cost = np.empty(users, np.float64)
    for user in range(users):
        local_cost[user] = cycles_per_bit[user_scenario[user]] * task[user] / local_cpu[user]
        if choice[user] < 0:
            leave[user] = -local_cost[user]
    for server in range(servers):
        if not dirty[server]:
            continue
        begin, end = start[server], start[server + 1]
        top, runner = tops[server], runners[server]
        cycles = cycles_per_bit[server_scenario[server]]
        for k in range(begin, end):
            change, others_root = 0.0, 0.0
            for m in range(begin, end):
                if m == k:
                    continue
                kept_top = received[top] if (k != top and m != top) else 0.0
                kept_runner = received[runner] if (runner >= 0 and k != runner and m != runner) else 0.0
                removable = 0.0
                if k != top and k != runner:
                    removable += received[k]
                rest = rests[server] - removable
                if m != top and m != runner:
                    rest -= received[m]
                remainder = kept_top + kept_runner + max(rest, 0.0)
                change += _scaled_delay(bits[m], received[m] / (remainder + noise[m])) - transmission[m]
                others_root += root[m]
            computing = -cycles * root[k] * (root_sum[server] + others_root) / cpu[server]
            leave[member_user[k]] = change - transmission[k] + computing

    for link in range(links):
        server = link_server[link]
        if not dirty[server]:
            continue
        user, scenario = link_user[link], link_scenario[link]
        joining = power[link] * gain[link]
        change = 0.0
        for m in range(start[server], start[server + 1]):
            repriced = _scaled_delay(bits[m], received[m] / (interference[m] + joining + noise[m]))
            change += repriced - transmission[m]
        own = task[user]
        joiner = _scaled_delay(
            _scaled_bits(own, bandwidth[scenario]), joining / (band_total[server] + noise_power[scenario])
        )
        own_root = math.sqrt(own)
        computing = cycles_per_bit[scenario] * own_root * (2.0 * root_sum[server] + own_root) / cpu[server]
        join[link] = joiner + change + computing
    link_delta = np.empty(links, np.float64)
    for link in range(links):
        delta = leave[link_user[link]] + join[link]
        link_delta[link] = math.inf if choice[link_user[link]] == link or math.isnan(delta) else delta

    local_delta = np.full(users, math.inf)
    for user in range(users):
        if local_cpu[user] > 0 and choice[user] >= 0:
            delta = leave[user] + local_cost[user]
            local_delta[user] = math.inf if math.isnan(delta) else delta

    total = np.zeros(num_scenarios, np.float64)
    for server in range(servers):
        cost = cycles_per_bit[server_scenario[server]] * (root_sum[server] * root_sum[server]) / cpu[server]
        sent = 0.0
        for k in range(start[server], start[server + 1]):
            sent += transmission[k]
        total[server_scenario[server]] += cost + sent
    for user in range(users):
        if choice[user] < 0:
            total[user_scenario[user]] += local_cost[user]
    return link_delta, local_delta, total


@_kernel
def _select(
    choice, link_delta, local_delta, total, link_user, link_server, user_scenario, num_servers, relative, passes, live
):
    """(target [U], moved [A]): the moves of the oracle's ``_disjoint_improving_moves``, as the
    new choice of every user (its old one if it does not move) and the users that move; only
    the users of scenarios marked ``live`` [B] may move."""
    users, links = choice.shape[0], link_delta.shape[0]
    threshold = np.empty(users, np.float64)
    for user in range(users):
        value = total[user_scenario[user]]
        threshold[user] = relative * (value if math.isfinite(value) else 0.0)
    user_start = np.zeros(users + 1, np.int64)
    for link in range(links):
        user_start[link_user[link] + 1] += 1
    for user in range(users):
        user_start[user + 1] += user_start[user]
    home = np.empty(users, np.int64)
    for user in range(users):
        home[user] = num_servers if choice[user] < 0 else link_server[choice[user]]
    accepted = np.zeros(users, np.bool_)
    target = choice.copy()
    touched = np.zeros(num_servers + 1, np.bool_)
    improvement = np.empty(users, np.float64)
    proposal = np.empty(users, np.int64)
    goal = np.empty(users, np.int64)
    best_at = np.empty(num_servers, np.int64)
    for _ in range(passes):
        for user in range(users):
            improvement[user] = -math.inf
            proposal[user] = -1
            goal[user] = num_servers
            if accepted[user] or touched[home[user]] or not live[user_scenario[user]]:
                continue
            best_link, best_delta = -1, math.inf
            for link in range(user_start[user], user_start[user + 1]):
                delta = link_delta[link]
                if delta < -threshold[user] and not touched[link_server[link]] and delta < best_delta:
                    best_link, best_delta = link, delta
            local = local_delta[user] if local_delta[user] < -threshold[user] else math.inf
            if local < best_delta:
                improvement[user], proposal[user], goal[user] = -local, -1, num_servers
            elif best_link >= 0:
                improvement[user], proposal[user], goal[user] = -best_delta, best_link, link_server[best_link]
        best_at[:] = -1
        for user in range(users):
            if not improvement[user] > threshold[user]:
                continue
            for server in (home[user], goal[user]):
                if server < num_servers and (best_at[server] < 0 or improvement[user] > improvement[best_at[server]]):
                    best_at[server] = user
        won = False
        for user in range(users):
            if not improvement[user] > threshold[user]:
                continue
            wins = True
            for server in (home[user], goal[user]):
                if server < num_servers and best_at[server] != user:
                    wins = False
            if wins:
                won = True
                accepted[user] = True
                target[user] = proposal[user]
                touched[home[user]] = True
                touched[goal[user]] = True
                touched[num_servers] = False
        if not won:
            break
    return target, np.nonzero(accepted)[0]


@_kernel
def _improve(
    choice,
    link_user,
    link_server,
    gain,
    power,
    task,
    local_cpu,
    cpu,
    user_scenario,
    server_scenario,
    link_scenario,
    bandwidth,
    noise_power,
    cycles_per_bit,
    rounds,
    relative,
    passes,
):
    num_scenarios, num_servers = bandwidth.shape[0], cpu.shape[0]
    dirty = np.ones(num_servers, np.bool_)
    leave = np.zeros(choice.shape[0], np.float64)
    join = np.zeros(gain.shape[0], np.float64)
    live = np.empty(num_scenarios, np.bool_)
    for round_index in range(rounds.max() if rounds.shape[0] else 0):
        for scenario in range(num_scenarios):
            live[scenario] = rounds[scenario] > round_index
        link_delta, local_delta, total = _move_table(
            choice,
            link_user,
            link_server,
            gain,
            power,
            task,
            local_cpu,
            cpu,
            user_scenario,
            server_scenario,
            link_scenario,
            bandwidth,
            noise_power,
            cycles_per_bit,
            num_scenarios,
            dirty,
            leave,
            join,
        )
        target, moved = _select(
            choice,
            link_delta,
            local_delta,
            total,
            link_user,
            link_server,
            user_scenario,
            num_servers,
            relative,
            passes,
            live,
        )
        if moved.shape[0] == 0:
            break
        dirty[:] = False
        for user in moved:
            if choice[user] >= 0:
                dirty[link_server[choice[user]]] = True
            choice[user] = target[user]
        for user in moved:
            if choice[user] >= 0:
                dirty[link_server[choice[user]]] = True
    return choice


def kernel_array(tensor: torch.Tensor, dtype: type) -> np.ndarray:
    """``tensor`` as a C-contiguous numpy array of ``dtype``: a view of a CPU tensor where it
    already is one (the common case, without detach and cpu's overhead), else a copy."""
    try:
        array = tensor.numpy()
    except (RuntimeError, TypeError):  # it requires grad, or lives on another device
        array = tensor.detach().cpu().numpy()
    return array if array.dtype == dtype and array.flags.c_contiguous else np.ascontiguousarray(array, dtype=dtype)


def _inputs(batch: Batch, choice: torch.Tensor, link_power: torch.Tensor) -> tuple[list, list]:
    """The kernels' float64 and int64 arrays (views of the CPU tensors where they already are)."""
    floats = [
        kernel_array(t, np.float64)
        for t in (
            batch.gain,
            link_power,
            batch.task_size,
            batch.local_cpu,
            batch.cpu,
            batch.bandwidth,
            batch.noise_power,
            batch.cycles_per_bit,
        )
    ]
    ints = [
        kernel_array(t, np.int64)
        for t in (
            choice,
            batch.link_user,
            batch.link_server,
            batch.user_scenario,
            batch.server_scenario,
            batch.link_scenario,
        )
    ]
    return floats, ints


def compiled_improve(
    batch: Batch,
    choice: torch.Tensor,
    link_power: torch.Tensor,
    rounds: int | torch.Tensor,
    relative: float,
    passes: int,
) -> torch.Tensor:
    """[U] association after up to ``rounds`` rounds (see :func:`.moves.improve`); ``rounds``
    is one count for the batch or [B] one per scenario (a scenario then moves exactly as it
    would alone, whatever else is in the batch)."""
    per_scenario = torch.as_tensor(rounds, dtype=torch.int64).expand(batch.num_scenarios)
    if batch.num_users == 0 or not bool((per_scenario > 0).any()):
        return choice.clone()
    floats, ints = _inputs(batch, choice, link_power)
    gain, power, task, local_cpu, cpu, bandwidth, noise_power, cycles_per_bit = floats
    chosen, link_user, link_server, user_scenario, server_scenario, link_scenario = ints
    result = _improve(
        chosen.copy(),
        link_user,
        link_server,
        gain,
        power,
        task,
        local_cpu,
        cpu,
        user_scenario,
        server_scenario,
        link_scenario,
        bandwidth,
        noise_power,
        cycles_per_bit,
        np.ascontiguousarray(per_scenario.numpy()),
        relative,
        passes,
    )
    return torch.from_numpy(result).to(choice.device)


@_kernel
def _association_totals(
    choice,
    link_user,
    link_server,
    gain,
    power,
    task,
    local_cpu,
    cpu,
    user_scenario,
    server_scenario,
    link_scenario,
    bandwidth,
    noise_power,
    cycles_per_bit,
):
    """[B] total delay of each scenario (see :func:`association_totals`)."""
    num_scenarios, servers = bandwidth.shape[0], cpu.shape[0]
    start, member_user, received, bits, noise = _members(
        choice, link_user, link_server, gain, power, task, link_scenario, bandwidth, noise_power, servers
    )
    total = np.zeros(num_scenarios, np.float64)
    for server in range(servers):
        begin, end = start[server], start[server + 1]
        top, _ = _top_two(received, begin, end)
        rest = 0.0
        root_sum = 0.0
        for k in range(begin, end):
            root_sum += math.sqrt(task[member_user[k]])
            if k != top:
                rest += received[k]
        sent = 0.0
        for k in range(begin, end):
            others = rest if k == top else received[top] + max(rest - received[k], 0.0)
            sent += _scaled_delay(bits[k], received[k] / (others + noise[k]))
        cost = cycles_per_bit[server_scenario[server]] * (root_sum * root_sum) / cpu[server]
        total[server_scenario[server]] += cost + sent
    for user in range(choice.shape[0]):
        if choice[user] < 0:
            total[user_scenario[user]] += cycles_per_bit[user_scenario[user]] * task[user] / local_cpu[user]
    return total


def association_totals(batch: Batch, choice: torch.Tensor, link_power: torch.Tensor) -> torch.Tensor:
    """[B] float64 total delay of every scenario when each user sends its whole task on its
    ``choice`` [U] (a link, or LOCAL) at ``link_power`` [E], idle links silent, CPU by KKT:
    sum_j (transmission of j's members + c (sum sqrt d)^2 / f_j) + local c d / f_loc.
    The objective of :func:`.objective.user_delays` for that allocation, up to float noise
    (+inf where a member's rate is 0 or a local user has no CPU). O(U + S + E)."""
    floats, ints = _inputs(batch, choice, link_power)
    gain, power, task, local_cpu, cpu, bandwidth, noise_power, cycles_per_bit = floats
    chosen, link_user, link_server, user_scenario, server_scenario, link_scenario = ints
    totals = _association_totals(
        chosen,
        link_user,
        link_server,
        gain,
        power,
        task,
        local_cpu,
        cpu,
        user_scenario,
        server_scenario,
        link_scenario,
        bandwidth,
        noise_power,
        cycles_per_bit,
    )
    return torch.from_numpy(totals)
