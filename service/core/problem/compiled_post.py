"""The default pipeline's steps around the move rounds and the power control, compiled (numba)
for the CPU: the network's association and powers, the power fill, the per-server power
control's setup and final comparison, the best-SNR floor and the one-hot allocation.

Each of these is a chain of 10 to 50 small tensor operations in torch (segment sums and
maxima, gathers, masks); at the sizes served, that per-operation overhead, not the
arithmetic, is the cost (about 2 ms of the 3.6 ms of post-processing at 90 x 30 dense). The
kernels here do the same arithmetic in one compiled pass each, in the same order (segment
sums in element order, as ``index_add_`` adds them; ties to the lowest index, as
:func:`.segment.segment_argmax`), so they return the same bits as the torch functions they
stand in for, which stay as the references the tests compare them with:

- :func:`network_association_start`: :func:`service.core.postprocess.network_choice` and
  :func:`service.core.postprocess.link_power`;
- :func:`compiled_fill_server_power`: :func:`.power.fill_server_power`;
- :func:`compiled_grouped_power`: :func:`.power.grouped_power`;
- :func:`compiled_best_snr_choice`: :func:`.moves.best_snr_choice`;
- :func:`compiled_one_hot_allocation`: ``one_hot_allocation`` of the post-processing
  (:func:`.power.one_hot`, idle links silenced, :func:`.objective.kkt_cpu_split`).

Transcendentals stay torch's: ``exp``, ``log``, ``log1p``, ``sigmoid`` and even ``sqrt`` are
applied by torch to tensors of the same length and order as in the torch functions (libm's
rounds the last bit differently on about 1 % of values; torch's float64 sqrt, unlike libm's,
is not always correctly rounded), between two kernels. The first call compiles
(a few seconds, cached on disk in ``__pycache__`` when writable).
"""

from __future__ import annotations

import math

import numba
import numpy as np
import torch

from .compiled_moves import kernel_array
from .compiled_power import _control
from .physics import LN2
from .power import _LOG_FLOOR
from .types import LOCAL, Allocation, Batch

_kernel = numba.njit(cache=True, error_model="numpy", nogil=True)


def _back(array: np.ndarray, like: torch.Tensor) -> torch.Tensor:
    """A kernel's result as a tensor on ``like``'s device (a view where that is the CPU)."""
    return torch.from_numpy(array).to(like.device)


def _floats(tensor: torch.Tensor) -> np.ndarray:
    return kernel_array(tensor, np.float64)


def _ints(tensor: torch.Tensor) -> np.ndarray:
    return kernel_array(tensor, np.int64)


@_kernel
def _soft_arguments(link_user, offload_score, local_score, has_local):
    """(link exponent [E], local exponent [U]) of the offload softmax: each score minus its
    user's peak over its links and, where the device has a CPU, its local score (the peak
    clamped at -1e30), as :func:`service.core.postprocess.soft_offload` forms them."""
    users, links = local_score.shape[0], offload_score.shape[0]
    peak = np.full(users, -math.inf)
    for link in range(links):
        user = link_user[link]
        if offload_score[link] > peak[user] or math.isnan(offload_score[link]):
            peak[user] = offload_score[link]  # NaN propagates, as torch's amax and maximum
    local_argument = np.empty(users, np.float64)
    for user in range(users):
        own = local_score[user] if has_local[user] else -math.inf
        if (own > peak[user] or math.isnan(own)) and not math.isnan(peak[user]):
            peak[user] = own
        if peak[user] < -1e30:
            peak[user] = -1e30
        local_argument[user] = own - peak[user]
    link_argument = np.empty(links, np.float64)
    for link in range(links):
        link_argument[link] = offload_score[link] - peak[link_user[link]]
    return link_argument, local_argument


@_kernel
def _network_choice(link_user, link_scenario, has_local, link_weight, local_exp, squashed, p_max):
    """(choice [U], power [E]): each user's largest softmax share (a link, lowest index on
    ties, or LOCAL when the local share is larger or the user has no link) from the softmax
    weights ``link_weight`` [E] and ``local_exp`` [U]; and each link's power
    ``squashed`` [E] (its sigmoid) x p_max [B]."""
    users, links = has_local.shape[0], link_weight.shape[0]
    local_weight = np.empty(users, np.float64)
    total = np.zeros(users, np.float64)
    for link in range(links):
        total[link_user[link]] += link_weight[link]
    for user in range(users):
        local_weight[user] = local_exp[user] if has_local[user] else 0.0
        total[user] = total[user] + local_weight[user]
        if total[user] < 1e-300:
            total[user] = 1e-300
    share = np.empty(links, np.float64)
    peak = np.full(users, -math.inf)
    for link in range(links):
        user = link_user[link]
        share[link] = link_weight[link] / total[user]
        if (share[link] > peak[user] or math.isnan(share[link])) and not math.isnan(peak[user]):
            peak[user] = share[link]  # NaN propagates, as torch's amax
    for user in range(users):
        if peak[user] == -math.inf:
            peak[user] = 0.0  # segment_max's empty value
    first = np.full(users, links, np.int64)
    for link in range(links):
        user = link_user[link]
        if share[link] >= peak[user] and link < first[user]:
            first[user] = link
    choice = np.empty(users, np.int64)
    for user in range(users):
        local = local_weight[user] / total[user]
        choice[user] = LOCAL if (local > peak[user] or first[user] == links) else first[user]
    power = np.empty(links, np.float64)
    for link in range(links):
        power[link] = squashed[link] * p_max[link_scenario[link]]
    return choice, power


def network_association_start(
    batch: Batch, offload: torch.Tensor, local: torch.Tensor, power: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """(choice [U], power [E]) of a canonical ``batch`` from the network's float64 scores
    ``offload`` [E], ``local`` [U] and ``power`` [E]: each user's largest-offload option
    (:func:`service.core.postprocess.network_choice`) and p_max·sigmoid(score)
    (:func:`service.core.postprocess.link_power`), the same bits."""
    link_user, has_local = _ints(batch.link_user), kernel_array(batch.has_local, np.bool_)
    link_argument, local_argument = _soft_arguments(link_user, _floats(offload), _floats(local), has_local)
    link_weight = torch.exp(torch.from_numpy(link_argument)).numpy()
    local_exp = torch.exp(torch.from_numpy(local_argument)).numpy()
    squashed = torch.sigmoid(power.detach().to(torch.float64)).numpy()
    choice, link_power = _network_choice(
        link_user, _ints(batch.link_scenario), has_local, link_weight, local_exp, squashed, _floats(batch.p_max)
    )
    return _back(choice, batch.gain), _back(link_power, batch.gain)


@_kernel
def _fill_server_power(choice, link_user, link_server, link_scenario, power, p_max, num_servers):
    """[E] :func:`.power.fill_server_power`: the carrying links' powers over their server's
    peak (1 where the peak is not positive) times p_max, 0 on idle links."""
    links = link_user.shape[0]
    peak = np.zeros(num_servers, np.float64)
    seen = np.zeros(num_servers, np.bool_)
    carried = np.empty(links, np.float64)
    for link in range(links):
        carried[link] = power[link] if choice[link_user[link]] == link else 0.0
        server = link_server[link]
        if not seen[server] or carried[link] > peak[server]:
            peak[server] = carried[link]
            seen[server] = True
    filled = np.zeros(links, np.float64)
    for link in range(links):
        if choice[link_user[link]] == link:
            top = peak[link_server[link]]
            ratio = carried[link] / top if top > 0 else 1.0
            filled[link] = ratio * p_max[link_scenario[link]]
    return filled


def compiled_fill_server_power(batch: Batch, choice: torch.Tensor, power: torch.Tensor) -> torch.Tensor:
    """[E] :func:`.power.fill_server_power` of ``choice`` [U] and ``power`` [E], the same bits."""
    filled = _fill_server_power(
        _ints(choice),
        _ints(batch.link_user),
        _ints(batch.link_server),
        _ints(batch.link_scenario),
        _floats(power),
        _floats(batch.p_max),
        batch.num_servers,
    )
    return _back(filled, batch.gain)


@_kernel
def _control_inputs(
    choice, link_user, link_server, link_scenario, gain, task, p_max, noise_power, bandwidth, initial_power, num_servers
):
    """The members of the power control of :func:`.power.grouped_power` and the inputs of
    :func:`.compiled_power.compiled_server_power_control`: member users and links [K], the
    full-power SNRs [K] (clamped at 1e-300 in ``capped``), the starts [3, K] (the group's
    weakest SNR, full power, the initial powers as clamped fractions), the scaled bits [K]
    and the CSR ``group_start`` [S + 1] with the members ``order`` [K] by server."""
    users = choice.shape[0]
    count = 0
    for user in range(users):
        if choice[user] != LOCAL:
            count += 1
    member_user = np.empty(count, np.int64)
    member_link = np.empty(count, np.int64)
    k = 0
    for user in range(users):
        if choice[user] != LOCAL:
            member_user[k], member_link[k] = user, choice[user]
            k += 1
    snr = np.empty(count, np.float64)
    capped = np.empty(count, np.float64)
    weakest = np.full(num_servers, math.inf)
    load = np.zeros(num_servers, np.int64)
    for k in range(count):
        link = member_link[k]
        scenario = link_scenario[link]
        snr[k] = gain[link] * p_max[scenario] / noise_power[scenario]
        capped[k] = snr[k] if not snr[k] < 1e-300 else 1e-300
        server = link_server[link]
        if snr[k] < weakest[server]:
            weakest[server] = snr[k]
        load[server] += 1
    starts = np.empty((3, count), np.float64)
    bits = np.empty(count, np.float64)
    for k in range(count):
        link = member_link[k]
        scenario = link_scenario[link]
        server = link_server[link]
        fraction = initial_power[link] / p_max[scenario]
        if math.isnan(fraction):
            fraction = 0.0
        fraction = min(max(fraction, 0.0), 1.0)
        starts[0, k] = weakest[server]
        starts[1, k] = snr[k]
        starts[2, k] = fraction * snr[k]
        bits[k] = task[member_user[k]] * LN2 / bandwidth[scenario]
    group_start = np.zeros(num_servers + 1, np.int64)
    for server in range(num_servers):
        group_start[server + 1] = group_start[server] + load[server]
    fill = group_start[:num_servers].copy()
    order = np.empty(count, np.int64)
    for k in range(count):
        server = link_server[member_link[k]]
        order[fill[server]] = k
        fill[server] += 1
    return member_user, member_link, capped, starts, bits, group_start, order


@_kernel
def _exclusive_sinr(member_link, link_server, link_scenario, gain, noise_power, member_power, num_servers):
    """[K] SINR of each member at ``member_power`` [K] under the other members of its server
    (:func:`.power.transmission_delays`: the loudest member's others summed directly, the
    rest as loudest + (rest - own), clamped at 0)."""
    count = member_link.shape[0]
    received = np.empty(count, np.float64)
    top = np.full(num_servers, -1, np.int64)
    for k in range(count):
        link = member_link[k]
        received[k] = member_power[k] * gain[link]
        server = link_server[link]
        if top[server] < 0 or received[k] > received[top[server]]:
            top[server] = k
    rest = np.zeros(num_servers, np.float64)
    for k in range(count):
        server = link_server[member_link[k]]
        if top[server] != k:
            rest[server] += received[k]
    sinr = np.empty(count, np.float64)
    for k in range(count):
        link = member_link[k]
        server = link_server[link]
        if top[server] == k:
            others = rest[server]
        else:
            spare = rest[server] - received[k]
            others = received[top[server]] + (spare if not spare < 0.0 else 0.0)
        sinr[k] = received[k] / (others + noise_power[link_scenario[link]])
    return sinr


@_kernel
def _keep_better(
    member_user,
    member_link,
    link_server,
    link_scenario,
    task,
    bandwidth,
    tuned,
    tuned_nats,
    initial_power,
    start_nats,
    num_links,
    num_servers,
):
    """[E] the final powers of :func:`.power.grouped_power`: each server's members at their
    tuned powers unless the server's transmission delay at ``initial_power`` is not worse."""
    count = member_user.shape[0]
    tuned_delay = np.zeros(num_servers, np.float64)
    start_delay = np.zeros(num_servers, np.float64)
    for k in range(count):
        link = member_link[k]
        server, band = link_server[link], bandwidth[link_scenario[link]]
        bits = task[member_user[k]] * LN2
        tuned_delay[server] += bits / (band * tuned_nats[k])
        start_delay[server] += bits / (band * start_nats[k])
    power = np.zeros(num_links, np.float64)
    for k in range(count):
        link = member_link[k]
        server = link_server[link]
        power[link] = initial_power[link] if not (tuned_delay[server] < start_delay[server]) else tuned[k]
    return power


def compiled_grouped_power(batch: Batch, choice: torch.Tensor, initial_power: torch.Tensor, steps: int) -> torch.Tensor:
    """[E] :func:`.power.grouped_power` of ``choice`` [U] from ``initial_power`` [E], the same bits."""
    link_server, link_scenario, gain = _ints(batch.link_server), _ints(batch.link_scenario), _floats(batch.gain)
    task, p_max, noise_power = _floats(batch.task_size), _floats(batch.p_max), _floats(batch.noise_power)
    bandwidth, initial = _floats(batch.bandwidth), _floats(initial_power)
    member_user, member_link, capped, starts, bits, group_start, order = _control_inputs(
        _ints(choice),
        _ints(batch.link_user),
        link_server,
        link_scenario,
        gain,
        task,
        p_max,
        noise_power,
        bandwidth,
        initial,
        batch.num_servers,
    )
    if member_user.shape[0] == 0:
        return torch.zeros_like(batch.gain)
    log_cap = torch.from_numpy(capped).log()
    best_log, _ = _control(bits, log_cap.numpy(), starts, group_start, order, steps, _LOG_FLOOR)
    fraction = (torch.from_numpy(best_log) - log_cap).exp().clamp(max=1.0)
    tuned = (fraction * torch.from_numpy(p_max)[torch.from_numpy(link_scenario)[torch.from_numpy(member_link)]]).numpy()
    servers = batch.num_servers
    tuned_sinr = _exclusive_sinr(member_link, link_server, link_scenario, gain, noise_power, tuned, servers)
    start_sinr = _exclusive_sinr(
        member_link, link_server, link_scenario, gain, noise_power, initial[member_link], servers
    )
    power = _keep_better(
        member_user,
        member_link,
        link_server,
        link_scenario,
        task,
        bandwidth,
        tuned,
        torch.log1p(torch.from_numpy(tuned_sinr)).numpy(),
        initial,
        torch.log1p(torch.from_numpy(start_sinr)).numpy(),
        batch.num_links,
        servers,
    )
    return _back(power, batch.gain)


@_kernel
def _strongest_links(link_user, link_scenario, gain, p_max, noise_power, users):
    """(strongest [U], lone-user SNRs [K]): each user's strongest link (lowest index on ties,
    -1 without links) and, for the users with one (in user order), its full-power SNR."""
    strongest = np.full(users, -1, np.int64)
    for link in range(gain.shape[0]):
        user = link_user[link]
        if strongest[user] < 0 or gain[link] > gain[strongest[user]]:
            strongest[user] = link
    count = 0
    for user in range(users):
        if strongest[user] >= 0:
            count += 1
    snr = np.empty(count, np.float64)
    k = 0
    for user in range(users):
        link = strongest[user]
        if link >= 0:
            scenario = link_scenario[link]
            snr[k] = gain[link] * p_max[scenario] / noise_power[scenario]
            k += 1
    return strongest, snr


@_kernel
def _best_snr_choice(
    strongest, nats, link_server, link_scenario, user_scenario, task, local_cpu, cpu, bandwidth, cycles_per_bit
):
    """[U] :func:`.moves.best_snr_choice` from the strongest links and their ln(1 + SNR) ``nats`` [K]."""
    users = strongest.shape[0]
    choice = np.empty(users, np.int64)
    k = 0
    for user in range(users):
        cycles = cycles_per_bit[user_scenario[user]]
        local_cost = cycles * task[user] / local_cpu[user] if local_cpu[user] > 0 else math.inf
        lone_cost = math.inf
        link = strongest[user]
        if link >= 0:
            scenario = link_scenario[link]
            lone_cost = (
                task[user] * LN2 / (bandwidth[scenario] * nats[k]) + cycles * task[user] / cpu[link_server[link]]
            )
            k += 1
        choice[user] = LOCAL if local_cost < lone_cost else link
    return choice


def compiled_best_snr_choice(batch: Batch) -> torch.Tensor:
    """[U] :func:`.moves.best_snr_choice` of ``batch``, the same bits."""
    link_scenario = _ints(batch.link_scenario)
    strongest, snr = _strongest_links(
        _ints(batch.link_user),
        link_scenario,
        _floats(batch.gain),
        _floats(batch.p_max),
        _floats(batch.noise_power),
        batch.num_users,
    )
    choice = _best_snr_choice(
        strongest,
        torch.log1p(torch.from_numpy(snr)).numpy(),
        _ints(batch.link_server),
        link_scenario,
        _ints(batch.user_scenario),
        _floats(batch.task_size),
        _floats(batch.local_cpu),
        _floats(batch.cpu),
        _floats(batch.bandwidth),
        _floats(batch.cycles_per_bit),
    )
    return _back(choice, batch.gain)


@_kernel
def _one_hot_allocation(choice, link_user, link_server, root, cpu, power):
    """(offload [E], power [E], cpu share [E], local [U]) of an association: 1 on each
    chosen link and 0 elsewhere, the link's power where it carries, the KKT CPU split
    f_j sqrt(d_i) / sum of sqrt(d) over the server's carrying links, 1 for local users;
    ``root`` [E] is sqrt(d) of each link's user (torch's sqrt, whose last bit differs from
    libm's on some values)."""
    users, links, servers = choice.shape[0], link_user.shape[0], cpu.shape[0]
    offload = np.zeros(links, np.float64)
    sent = np.zeros(links, np.float64)
    weight = np.empty(links, np.float64)
    load = np.zeros(servers, np.float64)
    for link in range(links):
        carries = choice[link_user[link]] == link
        if carries:
            offload[link] = 1.0
            sent[link] = power[link]
        weight[link] = root[link] * offload[link]  # sqrt(d) sqrt(x), x = 0 or 1
        load[link_server[link]] += weight[link]
    share = np.empty(links, np.float64)
    for link in range(links):
        server = link_server[link]
        total = load[server] if load[server] > 0 else 1.0
        share[link] = weight[link] / total * cpu[server]
    local = np.empty(users, np.float64)
    for user in range(users):
        local[user] = 1.0 if choice[user] == LOCAL else 0.0
    return offload, sent, share, local


def compiled_one_hot_allocation(batch: Batch, choice: torch.Tensor, power: torch.Tensor) -> Allocation:
    """The allocation of ``choice`` [U] at ``power`` [E]: whole tasks, idle links silent, CPU
    by KKT (``one_hot_allocation`` of the post-processing), the same bits."""
    root = torch.sqrt(batch.task_size[batch.link_user])
    offload, sent, share, local = _one_hot_allocation(
        _ints(choice),
        _ints(batch.link_user),
        _ints(batch.link_server),
        _floats(root),
        _floats(batch.cpu),
        _floats(power),
    )
    return Allocation(*(_back(values, batch.gain) for values in (offload, sent, share, local)))
