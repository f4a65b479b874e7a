"""The association search of ``lognn-refine``, compiled (numba): the moves that make
:mod:`.local_search` win, priced with per-server power control, from a given start.

It searches the neighbourhoods of :func:`.local_search.search_association`, in the same
order, on one canonical cell (``problem.normalise``: b, c, p_max and noise all 1), where the
objective splits per server,

    sum_j [T_j(S_j) + (sum_{i in S_j} sqrt(d_i))^2 / f_j] + sum_{i local} d_i / f_i^loc,

T_j the transmission delay of server j's users S_j under power control (:func:`group_power`,
SEARCH_STEPS iterations, the search's own pricing):

- single moves: a user to another of its servers or to its own CPU. Every user's T without it
  is cached exactly; every link's T with its user added is cached exactly or as a bound (T plus
  the user's lone delay) until a candidate needs it: the candidates whose bound beats the best
  exact move are priced, most promising first, until an improving move is exact or none is
  left; only the entries of the servers a round touched go stale. The best improving moves on
  pairwise disjoint servers are applied together;
- when no move improves, pair swaps (two users on real servers trade servers); then
  displacement chains (a user makes way for another user, local or on another server, and
  goes to its own best other option: its CPU, as local_search's displacements, or a server);
  then group exchanges (two real servers trade their whole user groups; with an empty server
  that empties the other): each candidate's change is estimated from the move caches with the
  exact computing change, the SWAP_CANDIDATES most promising are priced exactly, the
  improving ones on disjoint servers applied;
- it stops at a local optimum of all four.

State lives in numpy arrays between kernel calls, and a call returns after about
``work_limit`` power controls, so the driver (:meth:`AssociationSearch.run`) checks the
clock between calls and keeps a time budget at any cell size. Each server's members are kept
sorted by user, so a group is priced in one order whatever the history: the answer depends
only on the start (and, when the budget ends it, on how far it got). The first call compiles
(a few seconds, cached on disk in ``__pycache__`` when writable); the solver processes run
``lognn-refine`` once at start-up (service.serving.isolation.warm_up_process), outside any
request.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import numpy as np
import torch

from service.core.problem import Allocation, Batch, Scale, denormalise, kkt_cpu_split, one_hot
from service.core.problem.compiled_moves import _kernel, _scaled_delay
from service.core.problem.compiled_power import _control
from service.core.problem.physics import scaled_bits, scaled_delay
from service.core.problem.power import _LOG_FLOOR

from .association_search import SEARCH_STEPS, SWAP_CANDIDATES
from .local_search import MIN_RELATIVE_IMPROVEMENT, POLISH_STEPS

# Power controls per kernel call: about a millisecond, so the clock is read often enough.
WORK_PER_CALL = 256
# Stale move candidates priced per batch, most promising first.
MOVE_CANDIDATES = 64
# Call status.
LOCAL_OPTIMUM = 0
MORE_WORK = 1


@_kernel
def group_power(bits, snr, steps, fraction):
    """T of one group sharing a band (canonical units: noise and p_max 1) under
    :func:`service.core.problem.power.server_power_control` with ``steps`` steps and no initial
    power, run by its compiled kernel; each member's power as a fraction of p_max is written
    to ``fraction`` [K]. ``bits`` [K] are the members' scaled bits, ``snr`` [K] their
    full-power SNRs; an empty group's T is 0."""
    count = bits.shape[0]
    if count == 0:
        return 0.0
    starts = np.empty((2, count))
    starts[0, :] = snr.min()
    starts[1, :] = snr
    log_cap = np.log(np.maximum(snr, 1e-300))
    best_log, delay = _control(bits, log_cap, starts, np.array([0, count]), np.arange(count), steps, _LOG_FLOOR)
    # Fractions from log differences, so a member held at its cap gets exactly p_max.
    fraction[:] = np.minimum(np.exp(best_log - log_cap), 1.0)
    return delay[0]


@_kernel
def _find_link(user_start, link_server, user, server):
    """The link of ``user`` to ``server`` (a user's links are sorted by server), -1 if none."""
    low, high = user_start[user], user_start[user + 1]
    while low < high:
        middle = (low + high) // 2
        if link_server[middle] < server:
            low = middle + 1
        else:
            high = middle
    if low < user_start[user + 1] and link_server[low] == server:
        return low
    return -1


@_kernel
def _home(choice, link_server, user):
    link = choice[user]
    return link_server[link] if link >= 0 else -1


@_kernel
def _price(cell, state, server, skip, added, added_snr):
    """T of ``server``'s members without user ``skip`` and with user ``added`` at full-power
    SNR ``added_snr`` (-1: none), in user order."""
    bits, snr_of_link, server_start = cell[0], cell[3], cell[8]
    choice, members, count = state[0], state[1], state[2]
    begin = server_start[server]
    size = count[server] + (1 if added >= 0 else 0) - (1 if skip >= 0 else 0)
    group_bits = np.empty(size)
    group_snr = np.empty(size)
    position = 0
    placed = added < 0
    for slot in range(begin, begin + count[server]):
        user = members[slot]
        if user == skip:
            continue
        if not placed and added < user:
            group_bits[position], group_snr[position] = bits[added], added_snr
            position += 1
            placed = True
        group_bits[position], group_snr[position] = bits[user], snr_of_link[choice[user]]
        position += 1
    if not placed:
        group_bits[position], group_snr[position] = bits[added], added_snr
    if size == 1:
        # A lone member sends at full power (what the power control keeps, without its steps).
        return _scaled_delay(group_bits[0], group_snr[0])
    return group_power(group_bits, group_snr, cell[11][0], np.empty(size))


@_kernel
def _price_moved_group(cell, state, source, target):
    """T of ``source``'s whole group on ``target`` (every member links to it)."""
    bits, link_server, snr_of_link, user_start, server_start = cell[0], cell[5], cell[3], cell[6], cell[8]
    members, count = state[1], state[2]
    size = count[source]
    group_bits = np.empty(size)
    group_snr = np.empty(size)
    for position in range(size):
        user = members[server_start[source] + position]
        group_bits[position] = bits[user]
        group_snr[position] = snr_of_link[_find_link(user_start, link_server, user, target)]
    return group_power(group_bits, group_snr, cell[11][0], np.empty(size))


@_kernel
def _insert(state, server_start, server, user):
    members, count = state[1], state[2]
    begin = server_start[server]
    position = begin + count[server]
    while position > begin and members[position - 1] > user:
        members[position] = members[position - 1]
        position -= 1
    members[position] = user
    count[server] += 1


@_kernel
def _remove(state, server_start, server, user):
    members, count = state[1], state[2]
    begin = server_start[server]
    end = begin + count[server]
    found = False
    for slot in range(begin, end - 1):
        if members[slot] == user:
            found = True
        if found:
            members[slot] = members[slot + 1]
    count[server] -= 1


@_kernel
def _touch(cell, state, server):
    """Recompute ``server``'s root sum and invalidate every cache entry that depends on it."""
    root, server_start, server_link = cell[1], cell[8], cell[9]
    bits = cell[0]
    members, count, root_sum, removal_ok, insertion_ok = state[1], state[2], state[4], state[6], state[8]
    total = 0.0
    total_bits = 0.0
    for slot in range(server_start[server], server_start[server] + count[server]):
        total += root[members[slot]]
        total_bits += bits[members[slot]]
        removal_ok[members[slot]] = False
    root_sum[server] = total
    state[9][server] = total_bits
    for slot in range(server_start[server], server_start[server + 1]):
        insertion_ok[server_link[slot]] = False


@_kernel
def _refresh(cell, state):
    """Price every stale removal entry (the users of the servers touched since); how many.
    Stale insertion entries stay bounds until a move needs them (:func:`_apply_moves`)."""
    link_server = cell[5]
    choice, removal, removal_ok = state[0], state[5], state[6]
    work = 0
    for user in range(choice.shape[0]):
        if removal_ok[user]:
            continue
        home = _home(choice, link_server, user)
        removal[user] = 0.0 if home < 0 else _price(cell, state, home, user, -1, 0.0)
        removal_ok[user] = True
        if home >= 0:
            work += 1
    return work


@_kernel
def _price_insertion(cell, state, link):
    """Make the insertion entry of ``link`` exact: its server's T with its user added."""
    snr_of_link, link_user, link_server = cell[3], cell[4], cell[5]
    state[7][link] = _price(cell, state, link_server[link], -1, link_user[link], snr_of_link[link])
    state[8][link] = True


@_kernel
def _equal_power_delay(bits, size):
    """T of ``size`` members with scaled ``bits`` in all at equal received power, interference
    dominating (SINR 1 / (size - 1)); a lone member counts one nat per second. A guess that
    only orders candidates (association_search._equal_power_delay)."""
    if size == 0:
        return 0.0
    if size == 1:
        return bits / math.log(2.0)
    return bits / math.log(size / (size - 1.0))


@_kernel
def _insertion_guess(cell, state, link):
    """T of the link's server with its user added: exact when the entry is, else a guess, never
    below the bound T + the user's lone delay (each server's equal-power figure scaled by how
    much better its own power control does)."""
    bits, link_user, link_server, alone = cell[0], cell[4], cell[5], cell[10]
    count, transmission, server_bits, insertion, insertion_ok = state[2], state[3], state[9], state[7], state[8]
    if insertion_ok[link]:
        return insertion[link]
    server = link_server[link]
    size = count[server]
    bound = transmission[server] + alone[link]
    if size == 0:
        return bound
    calibration = 1.0
    if size >= 2:
        calibration = transmission[server] / max(_equal_power_delay(server_bits[server], size), 1e-300)
    grown = _equal_power_delay(server_bits[server] + bits[link_user[link]], size + 1) * calibration
    return max(bound, grown)


@_kernel
def _objective(cell, state):
    local_cost, cpu = cell[2], cell[7]
    choice, transmission, root_sum = state[0], state[3], state[4]
    total = 0.0
    for server in range(cpu.shape[0]):
        total += transmission[server] + root_sum[server] * root_sum[server] / cpu[server]
    for user in range(choice.shape[0]):
        if choice[user] < 0:
            total += local_cost[user]
    return total


@_kernel
def _computing_change(root_sum, cpu, server, removed, added):
    """Change of ``server``'s computing delay when roots ``removed`` leave and ``added`` join."""
    before = root_sum[server]
    after = before - removed + added
    return (after * after - before * before) / cpu[server]


@_kernel
def _leave_changes(cell, state):
    """[N] change of the objective when each user leaves its place (its server, or its own
    CPU), from the caches."""
    root, local_cost, cpu, link_server = cell[1], cell[2], cell[7], cell[5]
    choice, transmission, root_sum, removal = state[0], state[3], state[4], state[5]
    leave = np.empty(choice.shape[0])
    for user in range(choice.shape[0]):
        home = _home(choice, link_server, user)
        if home < 0:
            leave[user] = -local_cost[user]
        else:
            leave[user] = removal[user] - transmission[home] + _computing_change(root_sum, cpu, home, root[user], 0.0)
    return leave


@_kernel
def _join_change(cell, state, link, inserted):
    """Change of the objective when the link's user joins its server (leaving aside where it
    leaves), its server's new T being ``inserted``."""
    root, cpu, link_user, link_server = cell[1], cell[7], cell[4], cell[5]
    transmission, root_sum = state[3], state[4]
    server = link_server[link]
    return inserted - transmission[server] + _computing_change(root_sum, cpu, server, 0.0, root[link_user[link]])


@_kernel
def _disjoint(change, first, second, third, threshold, num_servers):
    """Indices of the candidates with ``change`` < -``threshold``, best first, none sharing a
    server (``first``, ``second``, ``third``; -1: none) with one taken before, so that their
    changes add up."""
    busy = np.zeros(num_servers, np.bool_)
    picked = []
    for index in np.argsort(change, kind="mergesort"):
        if not change[index] < -threshold:
            break
        servers = (first[index], second[index], third[index])
        free = True
        for server in servers:
            if server >= 0 and busy[server]:
                free = False
        if not free:
            continue
        for server in servers:
            if server >= 0:
                busy[server] = True
        picked.append(index)
    return picked


@_kernel
def _relocate(cell, state, user, link, new_transmission):
    """Move ``user`` to ``link`` (-1: its own CPU); ``new_transmission`` is the new T of the
    link's server. The old server's T must already be set by the caller."""
    server_start, link_server = cell[8], cell[5]
    choice, transmission = state[0], state[3]
    home = _home(choice, link_server, user)
    if home >= 0:
        _remove(state, server_start, home, user)
    choice[user] = link
    if link >= 0:
        server = link_server[link]
        _insert(state, server_start, server, user)
        transmission[server] = new_transmission


@_kernel
def _best_exact_moves(cell, state, leave):
    """Per user, the best move whose price is exact: (change [N], target link [N], -1 for its
    own CPU, -2 for none)."""
    local_cost, user_start, link_server = cell[2], cell[6], cell[5]
    choice, insertion, insertion_ok = state[0], state[7], state[8]
    users = choice.shape[0]
    change = np.full(users, math.inf)
    target = np.full(users, -2)
    for user in range(users):
        home = _home(choice, link_server, user)
        for link in range(user_start[user], user_start[user + 1]):
            if link_server[link] == home or not insertion_ok[link]:
                continue
            delta = leave[user] + _join_change(cell, state, link, insertion[link])
            if delta < change[user]:
                change[user], target[user] = delta, link
        if home >= 0 and math.isfinite(local_cost[user]):
            delta = leave[user] + local_cost[user]
            if delta < change[user]:
                change[user], target[user] = delta, -1
    return change, target


@_kernel
def _price_promising(cell, state, leave, threshold, best):
    """Price the MOVE_CANDIDATES stale insertion entries whose moves look best (by guess) among
    those whose bound beats min(-threshold, ``best``); how many were priced."""
    link_user, link_server, alone = cell[4], cell[5], cell[10]
    choice, transmission, insertion_ok = state[0], state[3], state[8]
    links = link_user.shape[0]
    limit = min(-threshold, best)
    guess = np.full(links, math.inf)
    pending = 0
    for link in range(links):
        user, server = link_user[link], link_server[link]
        if insertion_ok[link] or _home(choice, link_server, user) == server:
            continue
        bound = leave[user] + _join_change(cell, state, link, transmission[server] + alone[link])
        if bound < limit:
            guess[link] = leave[user] + _join_change(cell, state, link, _insertion_guess(cell, state, link))
            pending += 1
    if pending == 0:
        return 0
    order = np.argsort(guess, kind="mergesort")
    priced = min(pending, MOVE_CANDIDATES)
    for index in range(priced):
        _price_insertion(cell, state, order[index])
    return priced


@_kernel
def _apply_moves(cell, state, threshold):
    """Improving single moves on disjoint servers, the best first, applied: (how many, power
    controls spent).

    Stale insertion entries are bounds: the candidates whose bound beats the best exact move
    are priced, most promising first, MOVE_CANDIDATES at a time, until none is left or, after
    one batch, an improving move is exact (as association_search.Search.best_moves); so none
    applied means no move improves."""
    link_server, num_servers = cell[5], cell[7].shape[0]
    choice, transmission, removal, insertion = state[0], state[3], state[5], state[7]
    users = choice.shape[0]
    leave = _leave_changes(cell, state)
    work = 0
    priced_once = False
    while True:
        change, target = _best_exact_moves(cell, state, leave)
        best = change.min() if users else math.inf
        if priced_once and best < -threshold:
            break
        priced = _price_promising(cell, state, leave, threshold, best)
        if priced == 0:
            break
        work += priced
        priced_once = True
    home_of = np.empty(users, np.int64)
    goal = np.empty(users, np.int64)
    for user in range(users):
        home_of[user] = _home(choice, link_server, user)
        goal[user] = link_server[target[user]] if target[user] >= 0 else -1
    picked = _disjoint(change, home_of, goal, np.full(users, -1), threshold, num_servers)
    for user in picked:
        home = home_of[user]
        if home >= 0:
            transmission[home] = removal[user]
        link = target[user]
        _relocate(cell, state, user, link, insertion[link] if link >= 0 else 0.0)
        if home >= 0:
            _touch(cell, state, home)
        if link >= 0:
            _touch(cell, state, link_server[link])
    return len(picked), work


@_kernel
def _keep_best(estimates, rows, estimate, a, b, c, d):
    """Insert (estimate, row (a, b, c, d)) into the ascending candidate list if it ranks;
    rows [C, 4]."""
    size = estimates.shape[0]
    if not estimate < estimates[size - 1]:
        return
    position = size - 1
    while position > 0 and estimates[position - 1] > estimate:
        estimates[position] = estimates[position - 1]
        rows[position, :] = rows[position - 1, :]
        position -= 1
    estimates[position] = estimate
    rows[position, 0], rows[position, 1], rows[position, 2], rows[position, 3] = a, b, c, d


@_kernel
def _apply_swaps(cell, state, threshold):
    """The best improving pair swaps (two users on real servers trade them); how many."""
    root, snr_of_link, link_server, user_start, cpu, server_start = cell[1], cell[3], cell[5], cell[6], cell[7], cell[8]
    choice, members, count, transmission, root_sum = state[0], state[1], state[2], state[3], state[4]
    leave = _leave_changes(cell, state)
    estimates = np.full(SWAP_CANDIDATES, math.inf)
    rows = np.full((SWAP_CANDIDATES, 4), -1)
    for first in range(choice.shape[0]):
        here = _home(choice, link_server, first)
        if here < 0:
            continue
        for link in range(user_start[first], user_start[first + 1]):
            there = link_server[link]
            if there == here:
                continue
            join = _join_change(cell, state, link, _insertion_guess(cell, state, link))
            for slot in range(server_start[there], server_start[there] + count[there]):
                second = members[slot]
                if second < first:
                    continue
                back = _find_link(user_start, link_server, second, here)
                if back < 0:
                    continue
                pair = 2.0 * root[first] * root[second] * (1.0 / cpu[here] + 1.0 / cpu[there])
                estimate = (
                    leave[first]
                    + join
                    + leave[second]
                    + _join_change(cell, state, back, _insertion_guess(cell, state, back))
                    - pair
                )
                _keep_best(estimates, rows, estimate, first, second, link, back)
    change = np.full(SWAP_CANDIDATES, math.inf)
    first_server = np.full(SWAP_CANDIDATES, -1)
    second_server = np.full(SWAP_CANDIDATES, -1)
    delays = np.zeros((SWAP_CANDIDATES, 2))
    for index in range(SWAP_CANDIDATES):
        if not math.isfinite(estimates[index]):
            break
        first, second, link, back = rows[index, 0], rows[index, 1], rows[index, 2], rows[index, 3]
        here, there = link_server[back], link_server[link]
        delays[index, 0] = _price(cell, state, here, first, second, snr_of_link[back])
        delays[index, 1] = _price(cell, state, there, second, first, snr_of_link[link])
        computing = _computing_change(root_sum, cpu, here, root[first], root[second]) + _computing_change(
            root_sum, cpu, there, root[second], root[first]
        )
        change[index] = delays[index, 0] - transmission[here] + delays[index, 1] - transmission[there] + computing
        first_server[index], second_server[index] = here, there
    picked = _disjoint(change, first_server, second_server, np.full(SWAP_CANDIDATES, -1), threshold, cpu.shape[0])
    for index in picked:
        first, second, link, back = rows[index, 0], rows[index, 1], rows[index, 2], rows[index, 3]
        here, there = first_server[index], second_server[index]
        _relocate(cell, state, first, link, delays[index, 1])
        _relocate(cell, state, second, back, delays[index, 0])
        _touch(cell, state, here)
        _touch(cell, state, there)
    return len(picked)


@_kernel
def _best_other_options(cell, state, leave):
    """Per user on a real server, its best move elsewhere by the caches (exact entries, else
    guesses): (change [N], target link [N], -1 for its own CPU, -2 for none)."""
    local_cost, user_start, link_server = cell[2], cell[6], cell[5]
    choice = state[0]
    users = choice.shape[0]
    change = np.full(users, math.inf)
    target = np.full(users, -2)
    for user in range(users):
        home = _home(choice, link_server, user)
        if home < 0:
            continue
        for link in range(user_start[user], user_start[user + 1]):
            if link_server[link] == home:
                continue
            delta = leave[user] + _join_change(cell, state, link, _insertion_guess(cell, state, link))
            if delta < change[user]:
                change[user], target[user] = delta, link
        if math.isfinite(local_cost[user]):
            delta = leave[user] + local_cost[user]
            if delta < change[user]:
                change[user], target[user] = delta, -1
    return change, target


@_kernel
def _apply_chains(cell, state, threshold):
    """The best improving displacement chains, applied; (how many, power controls spent).

    User i on a real server j makes way for user k (on another server, or local), which takes
    j, while i goes to its own best other option (its own CPU, or a server other than k's: that
    case is a swap). local_search's displacements are the chains that send i to its CPU; the
    others let a local user come back to a server whose user had a better place, which no
    single move finds (each step alone makes things worse)."""
    root, local_cost, snr_of_link, link_user, link_server = cell[1], cell[2], cell[3], cell[4], cell[5]
    cpu, server_start, server_link = cell[7], cell[8], cell[9]
    choice, transmission, root_sum, removal, insertion, insertion_ok = (
        state[0],
        state[3],
        state[4],
        state[5],
        state[7],
        state[8],
    )
    leave = _leave_changes(cell, state)
    option_change, option = _best_other_options(cell, state, leave)
    estimates = np.full(SWAP_CANDIDATES, math.inf)
    rows = np.full((SWAP_CANDIDATES, 4), -1)
    for first in range(choice.shape[0]):
        here = _home(choice, link_server, first)
        if here < 0 or option[first] == -2:
            continue
        goal = link_server[option[first]] if option[first] >= 0 else -1
        for slot in range(server_start[here], server_start[here + 1]):
            link = server_link[slot]
            second = link_user[link]
            there = _home(choice, link_server, second)
            if second == first or there == here or (goal >= 0 and there == goal):
                continue
            pair = 2.0 * root[first] * root[second] / cpu[here]
            estimate = (
                option_change[first]
                + leave[second]
                + _join_change(cell, state, link, _insertion_guess(cell, state, link))
                - pair
            )
            _keep_best(estimates, rows, estimate, first, second, link, option[first])
    change = np.full(SWAP_CANDIDATES, math.inf)
    servers = np.full((3, SWAP_CANDIDATES), -1)
    delays = np.zeros(SWAP_CANDIDATES)
    work = 0
    for index in range(SWAP_CANDIDATES):
        if not math.isfinite(estimates[index]):
            break
        first, second, link, target = rows[index, 0], rows[index, 1], rows[index, 2], rows[index, 3]
        here, there = link_server[link], _home(choice, link_server, second)
        delays[index] = _price(cell, state, here, first, second, snr_of_link[link])
        work += 1
        change[index] = (
            delays[index] - transmission[here] + _computing_change(root_sum, cpu, here, root[first], root[second])
        )
        if target >= 0:
            if not insertion_ok[target]:
                _price_insertion(cell, state, target)
                work += 1
            goal = link_server[target]
            change[index] += _join_change(cell, state, target, insertion[target])
            servers[2, index] = goal
        else:
            change[index] += local_cost[first]
        if there >= 0:
            change[index] += (
                removal[second] - transmission[there] + _computing_change(root_sum, cpu, there, root[second], 0.0)
            )
        else:
            change[index] -= local_cost[second]
        servers[0, index], servers[1, index] = here, there
    picked = _disjoint(change, servers[0], servers[1], servers[2], threshold, cpu.shape[0])
    for index in picked:
        first, second, link, target = rows[index, 0], rows[index, 1], rows[index, 2], rows[index, 3]
        here, there, goal = servers[0, index], servers[1, index], servers[2, index]
        if there >= 0:
            transmission[there] = removal[second]
        _relocate(cell, state, first, target, insertion[target] if target >= 0 else 0.0)
        _relocate(cell, state, second, link, delays[index])
        for server in (here, there, goal):
            if server >= 0:
                _touch(cell, state, server)
    return len(picked), work


@_kernel
def _group_alone(cell, state, source, target):
    """Sum of the lone-user delays of ``source``'s members on ``target``, +inf when one of
    them has no link to it."""
    alone, link_server, user_start, server_start = cell[10], cell[5], cell[6], cell[8]
    members, count = state[1], state[2]
    total = 0.0
    for slot in range(server_start[source], server_start[source] + count[source]):
        link = _find_link(user_start, link_server, members[slot], target)
        if link < 0:
            return math.inf
        total += alone[link]
    return total


@_kernel
def _apply_exchanges(cell, state, threshold):
    """The best improving exchanges of two real servers' whole groups (one may be empty:
    the other is emptied onto it); how many."""
    link_server, user_start, cpu, server_start = cell[5], cell[6], cell[7], cell[8]
    members, count, transmission, root_sum = state[1], state[2], state[3], state[4]
    servers = cpu.shape[0]
    square = root_sum * root_sum
    estimates = np.full(SWAP_CANDIDATES, math.inf)
    rows = np.full((SWAP_CANDIDATES, 4), -1)
    for first in range(servers):
        if count[first] == 0:
            continue
        # Every server all of first's members link to is one of its first member's.
        leader = members[server_start[first]]
        for link in range(user_start[leader], user_start[leader + 1]):
            second = link_server[link]
            if second == first or (count[second] > 0 and second < first):
                continue
            there = _group_alone(cell, state, first, second)
            back = _group_alone(cell, state, second, first)
            if not (math.isfinite(there) and math.isfinite(back)):
                continue
            computing = (
                square[first] / cpu[second]
                + square[second] / cpu[first]
                - square[first] / cpu[first]
                - square[second] / cpu[second]
            )
            estimate = there + back - transmission[first] - transmission[second] + computing
            _keep_best(estimates, rows, estimate, first, second, 0, 0)
    change = np.full(SWAP_CANDIDATES, math.inf)
    first_server = np.full(SWAP_CANDIDATES, -1)
    second_server = np.full(SWAP_CANDIDATES, -1)
    delays = np.zeros((SWAP_CANDIDATES, 2))
    for index in range(SWAP_CANDIDATES):
        if not math.isfinite(estimates[index]):
            break
        first, second = rows[index, 0], rows[index, 1]
        delays[index, 0] = _price_moved_group(cell, state, second, first)
        delays[index, 1] = _price_moved_group(cell, state, first, second)
        computing = (
            square[first] / cpu[second]
            + square[second] / cpu[first]
            - square[first] / cpu[first]
            - square[second] / cpu[second]
        )
        change[index] = delays[index, 0] + delays[index, 1] - transmission[first] - transmission[second] + computing
        first_server[index], second_server[index] = first, second
    picked = _disjoint(change, first_server, second_server, np.full(SWAP_CANDIDATES, -1), threshold, servers)
    for index in picked:
        first, second = first_server[index], second_server[index]
        leaving = members[server_start[first] : server_start[first] + count[first]].copy()
        arriving = members[server_start[second] : server_start[second] + count[second]].copy()
        for user in leaving:
            _relocate(cell, state, user, _find_link(user_start, link_server, user, second), delays[index, 1])
        for user in arriving:
            _relocate(cell, state, user, _find_link(user_start, link_server, user, first), delays[index, 0])
        transmission[first], transmission[second] = delays[index, 0], delays[index, 1]
        _touch(cell, state, first)
        _touch(cell, state, second)
    return len(picked)


@_kernel
def _search(cell, state, work_limit):
    """Rounds until a local optimum (LOCAL_OPTIMUM) or until about ``work_limit`` power
    controls are spent (MORE_WORK: call again)."""
    work = 0
    while work < work_limit:
        work += _refresh(cell, state)
        threshold = MIN_RELATIVE_IMPROVEMENT * abs(_objective(cell, state))
        applied, priced = _apply_moves(cell, state, threshold)
        work += priced
        if applied > 0:
            continue
        applied = _apply_swaps(cell, state, threshold)
        if applied == 0:
            applied, priced = _apply_chains(cell, state, threshold)
            work += priced
        if applied == 0:
            applied = _apply_exchanges(cell, state, threshold)
        if applied == 0:
            return LOCAL_OPTIMUM
        work += 2 * SWAP_CANDIDATES
    return MORE_WORK


@_kernel
def _initial_state(cell, choice):
    """The state arrays of a search from ``choice`` [N] (link or -1): the choice; the members
    of each server, sorted by user, in the slots of its links (a server never holds more users
    than link to it); their count, T and sum of sqrt(d) per server; per user its removal entry
    (its server's T without it) and whether that is exact; per link its insertion entry (its
    server's T with its user added) and whether that is exact; the scaled bits per server."""
    link_server, server_start = cell[5], cell[8]
    users, links, servers = choice.shape[0], link_server.shape[0], cell[7].shape[0]
    members = np.full(links, -1)
    count = np.zeros(servers, np.int64)
    transmission = np.zeros(servers)
    root_sum = np.zeros(servers)
    state = (
        choice.copy(),
        members,
        count,
        transmission,
        root_sum,
        np.zeros(users),
        np.zeros(users, np.bool_),
        np.zeros(links),
        np.zeros(links, np.bool_),
        np.zeros(servers),
    )
    for user in range(users):
        home = _home(choice, link_server, user)
        if home >= 0:
            _insert(state, server_start, home, user)
    for server in range(servers):
        transmission[server] = _price(cell, state, server, -1, -1, 0.0)
        _touch(cell, state, server)
    return state


@_kernel
def _polished_power(cell, state, steps):
    """[N] each user's power as a fraction of p_max after its server's power control with
    ``steps`` iterations (its first SEARCH_STEPS iterates are those the search priced, and the
    best is kept); 0 for local users."""
    bits, snr_of_link, server_start = cell[0], cell[3], cell[8]
    choice, members, count = state[0], state[1], state[2]
    power = np.zeros(choice.shape[0])
    for server in range(count.shape[0]):
        size = count[server]
        group = members[server_start[server] : server_start[server] + size]
        group_bits = np.empty(size)
        group_snr = np.empty(size)
        for position in range(size):
            group_bits[position] = bits[group[position]]
            group_snr[position] = snr_of_link[choice[group[position]]]
        fraction = np.empty(size)
        group_power(group_bits, group_snr, steps, fraction)
        for position in range(size):
            power[group[position]] = fraction[position]
    return power


def _numpy(tensor: torch.Tensor, dtype: type) -> np.ndarray:
    return np.ascontiguousarray(tensor.detach().cpu().numpy(), dtype=dtype)


def cell_arrays(canonical: Batch) -> tuple:
    """The kernels' view of a canonical batch of one scenario (links sorted by user, then
    server, as every Batch's): per user scaled bits, root, local cost (+inf without a local
    CPU); per link SNR, user, server, lone-user delay; the users' and servers' link lists; the
    servers' CPUs; the search's power-control steps."""
    task = _numpy(canonical.task_size, np.float64)
    local_cpu = _numpy(canonical.local_cpu, np.float64)
    link_user = _numpy(canonical.link_user, np.int64)
    link_server = _numpy(canonical.link_server, np.int64)
    snr = _numpy(canonical.gain, np.float64)
    # Canonical units: b = 1, and gains are full-power SNRs (p_max = noise = 1).
    scaled = scaled_bits(canonical.task_size.to(torch.float64), 1.0)
    bits = _numpy(scaled, np.float64)
    alone = _numpy(scaled_delay(scaled[canonical.link_user], canonical.gain.to(torch.float64)), np.float64)
    users, servers = task.shape[0], canonical.num_servers
    user_start = np.zeros(users + 1, np.int64)
    np.cumsum(np.bincount(link_user, minlength=users), out=user_start[1:])
    server_start = np.zeros(servers + 1, np.int64)
    np.cumsum(np.bincount(link_server, minlength=servers), out=server_start[1:])
    server_link = np.argsort(link_server, kind="stable").astype(np.int64)
    local_cost = np.where(local_cpu > 0, task / np.where(local_cpu > 0, local_cpu, 1.0), math.inf)
    return (
        bits,
        np.sqrt(task),
        local_cost,
        snr,
        link_user,
        link_server,
        user_start,
        _numpy(canonical.cpu, np.float64),
        server_start,
        server_link,
        alone,
        np.array([SEARCH_STEPS], np.int64),
    )


class AssociationSearch:
    """One compiled search of a canonical cell from a start ``choice`` [N] (canonical link or
    LOCAL; every user's option must exist in the canonical cell)."""

    def __init__(self, canonical: Batch, choice: torch.Tensor) -> None:
        self.canonical = canonical
        self.cell = cell_arrays(canonical)
        self.state = _initial_state(self.cell, _numpy(choice, np.int64))

    @property
    def choice(self) -> torch.Tensor:
        return torch.from_numpy(self.state[0].copy())

    def objective(self) -> float:
        """The canonical objective of the current association as the search priced it."""
        return float(_objective(self.cell, self.state))

    def run(
        self, deadline: float | None = None, reserve_s: float = 0.0, clock: Callable[[], float] = time.perf_counter
    ) -> bool:
        """Search until a local optimum (True) or until the next call, judging by the last
        one, would end after ``deadline - reserve_s`` (False); None: no deadline."""
        last_call = 0.0
        while True:
            started = clock()
            if deadline is not None and started + last_call + reserve_s > deadline:
                return False
            if _search(self.cell, self.state, WORK_PER_CALL) == LOCAL_OPTIMUM:
                return True
            last_call = clock() - started

    def allocation(self, scale: Scale, steps: int = POLISH_STEPS) -> Allocation:
        """The current association in the scenario's own units: each server's power control
        run for ``steps``, the CPU split by KKT, local users on their device."""
        canonical = self.canonical
        choice = self.choice
        offload, local = one_hot(canonical, choice)
        fraction = torch.from_numpy(_polished_power(self.cell, self.state, steps))
        power = offload * fraction[canonical.link_user]
        return denormalise(Allocation(offload, power, kkt_cpu_split(canonical, offload), local), scale)
