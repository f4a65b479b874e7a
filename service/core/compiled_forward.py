"""The LOGNN forward pass (:mod:`service.core.model`), compiled (numba) for the CPU inference path.

:class:`CompiledForward` is built once from an eval-mode :class:`~service.core.model.LOGNN`: it
copies the parameters to contiguous float32 arrays and computes :func:`~.model.regime_features`
(or :func:`~.model.minimal_features`) and the network in compiled kernels, single-threaded.
At the sizes served the torch forward costs its number of tensor operations (about 150 of
them, 2 ms at 90 x 30) far more than its arithmetic; here the same arithmetic runs in one loop
nest per stage (under 1 ms at 90 x 30). Two things stay torch's, where its kernels are the
faster: the per-link logs of the features (its vectorised log and log1p on whole arrays,
between compiled stages) and, from TORCH_LAYERS_FROM nodes on, the per-node dense layers
(sgemm); see :class:`CompiledForward` and docs/BENCHMARKS.md, "Forward pass".

The torch model stays the one definition: this file mirrors it operation by operation, in
float32 where torch uses float32 and float64 where the features do (I, I*, L and the SNRs),
and ``tests/service/core/test_compiled_forward.py`` ties the two together on cells of every
family, alone and batched. The remaining differences are float rounding: libm's expf and the
few per-node logf against torch's vectorised ones (1 ulp), and the summation order of the
matrix products (torch's sgemm blocks, these kernels sum in index order). Training and
fine-tuning keep the torch model (they need gradients); :func:`supports` says which configs
this engine covers (not ``link_messages``), and callers fall back to torch for the others.

The kernels follow the house style of :mod:`.problem.compiled_moves`: ``njit(cache=True)``
(the first call compiles, 15-25 s on the shared 2-core VM, then loads from numba's disk cache
in ``__pycache__``), numpy's error model (x / 0 is inf as in torch). Cost: O(U + S + E) per
stage, times the layer widths.
"""

from __future__ import annotations

import copy
import math
from typing import cast

import numba
import numpy as np
import torch
from torch import nn

from .model import (
    COUNT_BOUND,
    COUNT_SCALE,
    LOG_BOUND,
    LOG_SCALE,
    LOGIT_BOUND,
    LOGNN,
    BipartiteAttention,
    LinkOutputs,
    LOGNNConfig,
    NodeEncoder,
)
from .problem.physics import LN2
from .problem.types import Batch

_kernel = numba.njit(cache=True, error_model="numpy", nogil=True)

# float32 constants: numba promotes float32 op Python float to float64, so each constant a
# float32 expression meets is a float32 global (frozen into the kernel at compile time).
_F32_LN2 = np.float32(LN2)
_F32_ONE = np.float32(1.0)
_F32_ZERO = np.float32(0.0)
_F32_TWO = np.float32(2.0)
_F32_SNR_FLOOR = np.float32(1e-30)
_F32_INV_LOG_SCALE = np.float32(1.0 / LOG_SCALE)
_F32_INV_COUNT_SCALE = np.float32(1.0 / COUNT_SCALE)
_F32_LOG_BOUND = np.float32(LOG_BOUND)
_F32_COUNT_BOUND = np.float32(COUNT_BOUND)
_F32_LOGIT_BOUND = np.float32(LOGIT_BOUND)
_F32_TOTAL_FLOOR = np.float32(1e-30)
_F32_NORM_EPS = np.float32(1e-5)
_F64_SNR_FLOOR = 1e-30
_INF32 = np.float32(np.inf)
# Nodes (users + servers) from which the per-node dense layers run as torch products: on the
# 2-core VM the two ways tie at 500 nodes (400 x 100) and torch's sgemm wins from 1000 on.
TORCH_LAYERS_FROM = 1000


def supports(config: LOGNNConfig) -> bool:
    """Whether :class:`CompiledForward` computes ``config``'s network: both feature sets, any
    widths and rounds, but not ``link_messages`` (torch answers those)."""
    return not config.link_messages


# --- graph and features ---------------------------------------------------------------------


@_kernel
def _graph(link_user, link_server, num_users, num_servers):
    """CSR structures of :class:`~.model.LinkGraph`: (user_rows [U + 1], server_rows [S + 1],
    by_server [E]) from the link ends [E] (links are sorted by user). ``by_server`` is the stable order of the links by server (a counting sort,
    the same order as torch's stable sort)."""
    links = link_server.shape[0]
    user_rows = np.zeros(num_users + 1, np.int64)
    for link in range(links):
        user_rows[link_user[link] + 1] += 1
    for user in range(num_users):
        user_rows[user + 1] += user_rows[user]
    server_rows = np.zeros(num_servers + 1, np.int64)
    for link in range(links):
        server_rows[link_server[link] + 1] += 1
    for server in range(num_servers):
        server_rows[server + 1] += server_rows[server]
    fill = server_rows[:num_servers].copy()
    by_server = np.empty(links, np.int64)
    for link in range(links):
        server = link_server[link]
        by_server[fill[server]] = link
        fill[server] += 1
    return user_rows, server_rows, by_server


@_kernel
def _log_feature(value):
    """A "log" feature: value / (5 ln 10) clamped to +-LOG_BOUND (NaN stays NaN, as torch's clamp)."""
    scaled = value * _F32_INV_LOG_SCALE
    if scaled < -_F32_LOG_BOUND:
        return -_F32_LOG_BOUND
    if scaled > _F32_LOG_BOUND:
        return _F32_LOG_BOUND
    return scaled


@_kernel
def _count_feature(value):
    """A "count" feature: value / 3 clamped to [0, COUNT_BOUND]."""
    scaled = value * _F32_INV_COUNT_SCALE
    if scaled < _F32_ZERO:
        return _F32_ZERO
    if scaled > _F32_COUNT_BOUND:
        return _F32_COUNT_BOUND
    return scaled


@_kernel
def _scenario_mean(values, offsets, scenario):
    """The mean of float32 ``values`` [X] over scenario ``scenario``'s elements
    ``offsets[scenario]:offsets[scenario + 1]``, summed in float64; 1 without any (as
    ``_scenario_means``)."""
    begin, end = offsets[scenario], offsets[scenario + 1]
    if end == begin:
        return _F32_ONE
    total = 0.0
    for k in range(begin, end):
        total += values[k]
    return np.float32(total / (end - begin))


@_kernel
def _link_snr(gain, link_scenario, p_max, noise_power):
    """[E] float64 SNR h p_max / sigma2 floored at SNR_FLOOR (:func:`.model._link_snr`): the
    ratio in float32 (the batch's dtype), the product in float64."""
    links = gain.shape[0]
    snr64 = np.empty(links, np.float64)
    for link in range(links):
        ratio = np.float64(p_max[link_scenario[link]] / noise_power[link_scenario[link]])
        value = np.float64(gain[link]) * ratio
        snr64[link] = value if value > _F64_SNR_FLOOR else _F64_SNR_FLOOR
    return snr64


@_kernel
def _regime_times(snr64, nats, work, cpu, link_scenario, link_server):
    """The lone times of :func:`.model.regime_features`: from the float64 SNRs ``snr64`` [E] and
    ``nats`` [E] = log1p(float32 snr) → (transmit, compute [E] float32: 1 / log2(1 + snr) and c /
    f per bit, and ``arguments`` [2, E]: the lone time t = transmit + compute and transmit /
    compute, whose logs come next). ``bit_time`` as torch computes LN2 / x: reciprocal(x) * LN2."""
    links = snr64.shape[0]
    transmit = np.empty(links, np.float32)
    compute = np.empty(links, np.float32)
    arguments = np.empty((2, links), np.float32)
    for link in range(links):
        transmit[link] = (_F32_ONE / nats[link]) * _F32_LN2
        compute[link] = work[link_scenario[link]] / cpu[link_server[link]]
        arguments[0, link] = transmit[link] + compute[link]
        arguments[1, link] = transmit[link] / compute[link]
    return transmit, compute, arguments


@_kernel
def _regime_best(snr64, log_snr, log_lone, task, link_user, link_server, user_rows, servers):
    """Each user's best links and what the servers hear: → (log_least [U] least log lone time,
    +inf without links; log_best_snr [U], -inf without links; root [U] sqrt d; regret [E];
    heard [4, S] float64 sums in link order (as index_add_) of snr, snr of best links, sqrt d of
    best links, best links; server_best_snr [S]; ``log_arguments`` [2, E] (SINR if every user
    takes its best, crowding k) and ``log1p_arguments`` [2, E] (I, the same SINR), whose logs
    come next)."""
    users, links = task.shape[0], snr64.shape[0]
    log_least = np.empty(users, np.float32)
    log_best_snr = np.empty(users, np.float32)
    root = np.empty(users, np.float32)
    for user in range(users):
        least, best = _INF32, -_INF32
        for link in range(user_rows[user], user_rows[user + 1]):
            if log_lone[link] < least:
                least = log_lone[link]
            if log_snr[link] > best:
                best = log_snr[link]
        log_least[user] = least
        log_best_snr[user] = best
        root[user] = np.float32(math.sqrt(task[user]))
    regret = np.empty(links, np.float32)
    is_best = np.empty(links, np.float64)
    heard = np.zeros((4, servers), np.float64)
    server_best_snr = np.full(servers, -_INF32, np.float32)
    for link in range(links):
        user, server = link_user[link], link_server[link]
        regret[link] = log_lone[link] - log_least[user]
        flag = 1.0 if regret[link] == _F32_ZERO else 0.0
        is_best[link] = flag
        heard[0, server] += snr64[link]
        heard[1, server] += snr64[link] * flag
        heard[2, server] += np.float64(root[user]) * flag
        heard[3, server] += flag
        if log_snr[link] > server_best_snr[server]:
            server_best_snr[server] = log_snr[link]
    log_arguments = np.empty((2, links), np.float32)
    log1p_arguments = np.empty((2, links), np.float32)
    for link in range(links):
        user, server = link_user[link], link_server[link]
        interference = np.float32(max(heard[0, server] - snr64[link], 0.0))
        best_interference = np.float32(max(heard[1, server] - snr64[link] * is_best[link], 0.0))
        load = np.float32(max(heard[2, server] - np.float64(root[user]) * is_best[link], 0.0))
        sinr_best = np.float32(snr64[link]) / (_F32_ONE + best_interference)
        if sinr_best < _F32_SNR_FLOOR:
            sinr_best = _F32_SNR_FLOOR
        log_arguments[0, link] = sinr_best
        log_arguments[1, link] = _F32_ONE + _F32_TWO * (load / root[user])
        log1p_arguments[0, link] = interference
        log1p_arguments[1, link] = sinr_best
    return log_least, log_best_snr, root, regret, heard, server_best_snr, log_arguments, log1p_arguments


@_kernel
def _regime_estimate(sinr_nats, compute, crowding):
    """[E] e = 1 / log2(1 + SINR if every user takes its best) + k t_c, from ``sinr_nats`` [E] =
    log1p of that SINR (its log comes next)."""
    estimate = np.empty(compute.shape[0], np.float32)
    for link in range(compute.shape[0]):
        estimate[link] = (_F32_ONE / sinr_nats[link]) * _F32_LN2 + compute[link] * crowding[link]
    return estimate


@_kernel
def _regime_assemble(
    log_snr, log_ratio, log_interference, log_sinr_best, log_crowding, log_estimate, regret, log_least, log_best_snr,
    root, heard, server_best_snr, task, cpu, local, work, link_user, link_server, user_scenario, server_scenario,
    user_offsets, server_offsets, user_rows, server_rows,
):  # fmt: skip
    """The features of :func:`.model.regime_features` from the logs of the stages before →
    (user [U, 6], server [S, 6], link [9, E]) float32: nodes node-major (a row per node), links
    feature-major (a row per feature, as torch). The few per-node logs use libm."""
    users, servers, links = task.shape[0], cpu.shape[0], log_snr.shape[0]
    scenarios = work.shape[0]
    link_features = np.empty((9, links), np.float32)
    for link in range(links):
        user, server = link_user[link], link_server[link]
        link_features[0, link] = _log_feature(log_snr[link])
        link_features[1, link] = _log_feature(log_snr[link] - log_best_snr[user])
        link_features[2, link] = _log_feature(log_snr[link] - server_best_snr[server])
        link_features[3, link] = _log_feature(log_ratio[link])
        link_features[4, link] = _log_feature(log_snr[link] - log_interference[link])
        link_features[5, link] = _log_feature(log_sinr_best[link])
        link_features[6, link] = _count_feature(regret[link])
        link_features[7, link] = _count_feature(log_crowding[link])
    for user in range(users):
        least = _INF32
        for link in range(user_rows[user], user_rows[user + 1]):
            if log_estimate[link] < least:
                least = log_estimate[link]
        for link in range(user_rows[user], user_rows[user + 1]):
            link_features[8, link] = _count_feature(log_estimate[link] - least)

    user_features = np.empty((users, 6), np.float32)
    mean_task = np.empty(scenarios, np.float32)
    mean_root = np.empty(scenarios, np.float32)
    for scenario in range(scenarios):
        mean_task[scenario] = _scenario_mean(task, user_offsets, scenario)
        mean_root[scenario] = _scenario_mean(root, user_offsets, scenario)
    for user in range(users):
        scenario = user_scenario[user]
        row = user_features[user]
        row[0] = _log_feature(np.float32(math.log(task[user] / mean_task[scenario])))
        has_local = local[user] > _F32_ZERO
        if has_local:
            local_time = work[scenario] / local[user]
            row[1] = _log_feature(np.float32(math.log(local_time)) - log_least[user])
        else:
            row[1] = _log_feature(_F32_ZERO)
        row[2] = _log_feature(log_best_snr[user])
        row[3] = _log_feature(log_least[user])
        row[4] = _count_feature(_F32_ONE if has_local else _F32_ZERO)
        row[5] = _count_feature(np.float32(math.log1p(np.float32(user_rows[user + 1] - user_rows[user]))))

    server_features = np.empty((servers, 6), np.float32)
    mean_cpu = np.empty(scenarios, np.float32)
    for scenario in range(scenarios):
        mean_cpu[scenario] = _scenario_mean(cpu, server_offsets, scenario)
    for server in range(servers):
        scenario = server_scenario[server]
        row = server_features[server]
        row[0] = _log_feature(np.float32(math.log(cpu[server] / mean_cpu[scenario])))
        row[1] = _log_feature(np.float32(math.log(cpu[server] / work[scenario])))
        row[2] = _log_feature(server_best_snr[server])
        row[3] = _count_feature(np.float32(math.log1p(np.float32(server_rows[server + 1] - server_rows[server]))))
        row[4] = _count_feature(np.float32(math.log1p(np.float32(heard[3, server]))))
        best_load = np.float32(heard[2, server])
        row[5] = _count_feature(np.float32(math.log1p(best_load / mean_root[scenario])))
    return user_features, server_features, link_features


def _log(values: np.ndarray) -> np.ndarray:
    """Elementwise ln of a float32 array by torch's vectorised kernel (the model's own)."""
    return torch.log(torch.from_numpy(values)).numpy()


def _log1p(values: np.ndarray) -> np.ndarray:
    """Elementwise ln(1 + x) of a float32 array by torch's vectorised kernel (the model's own)."""
    return torch.log1p(torch.from_numpy(values)).numpy()


def _regime_features(inputs: _Inputs) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`.model.regime_features` → (user [U, 6], server [S, 6], link [9, E]) float32.

    Four compiled stages with the per-link logs between them taken by torch's vectorised log
    and log1p, the very kernels the model's features use, on whole arrays (six calls): libm's
    scalar logf was three quarters of this pass. Every other operation is compiled, in the
    model's order and precision (float64 for the SNRs and the server sums)."""
    floats, index = inputs.floats, inputs.index
    link_user, link_server, link_scenario = index["link_user"], index["link_server"], index["link_scenario"]
    work = floats["cycles_per_bit"] * floats["bandwidth"]
    snr64 = _link_snr(floats["gain"], link_scenario, floats["p_max"], floats["noise_power"])
    snr = snr64.astype(np.float32)
    log_snr, nats = _log(snr), _log1p(snr)
    _, compute, arguments = _regime_times(snr64, nats, work, floats["cpu"], link_scenario, link_server)
    log_lone, log_ratio = _log(arguments)
    log_least, log_best_snr, root, regret, heard, server_best_snr, log_arguments, log1p_arguments = _regime_best(
        snr64, log_snr, log_lone, floats["task_size"], link_user, link_server, inputs.user_rows, floats["cpu"].shape[0]
    )
    log_sinr_best, log_crowding = _log(log_arguments)
    log_interference, sinr_nats = _log1p(log1p_arguments)
    log_estimate = _log(_regime_estimate(sinr_nats, compute, log_arguments[1]))
    return _regime_assemble(
        log_snr, log_ratio, log_interference, log_sinr_best, log_crowding, log_estimate, regret, log_least,
        log_best_snr, root, heard, server_best_snr, floats["task_size"], floats["cpu"], floats["local_cpu"], work,
        link_user, link_server, index["user_scenario"], index["server_scenario"], index["user_offsets"],
        index["server_offsets"], inputs.user_rows, inputs.server_rows,
    )  # fmt: skip


@_kernel
def _minimal_features(
    task, cpu, local, gain, user_scenario, server_scenario, link_scenario, bandwidth, noise_power, cycles_per_bit, p_max,
    user_offsets, server_offsets,
):  # fmt: skip
    """:func:`.model.minimal_features` → (user [U, 3], server [S, 2], link [1, E]) float32,
    laid out as :func:`_regime_features`'."""
    users, servers, links = task.shape[0], cpu.shape[0], gain.shape[0]
    scenarios = bandwidth.shape[0]
    work = np.empty(scenarios, np.float32)
    mean_task = np.empty(scenarios, np.float32)
    mean_cpu = np.empty(scenarios, np.float32)
    for scenario in range(scenarios):
        work[scenario] = cycles_per_bit[scenario] * bandwidth[scenario]
        mean_task[scenario] = _scenario_mean(task, user_offsets, scenario)
        mean_cpu[scenario] = _scenario_mean(cpu, server_offsets, scenario)
    user_features = np.empty((users, 3), np.float32)
    for user in range(users):
        scenario = user_scenario[user]
        has_local = local[user] > _F32_ZERO
        user_features[user, 0] = _log_feature(np.float32(math.log(task[user] / mean_task[scenario])))
        speed = np.float32(math.log(local[user] / work[scenario])) if has_local else _F32_ZERO
        user_features[user, 1] = _log_feature(speed)
        user_features[user, 2] = _count_feature(_F32_ONE if has_local else _F32_ZERO)
    server_features = np.empty((servers, 2), np.float32)
    for server in range(servers):
        scenario = server_scenario[server]
        server_features[server, 0] = _log_feature(np.float32(math.log(cpu[server] / mean_cpu[scenario])))
        server_features[server, 1] = _log_feature(np.float32(math.log(cpu[server] / work[scenario])))
    snr64 = _link_snr(gain, link_scenario, p_max, noise_power)
    link_features = np.empty((1, links), np.float32)
    for link in range(links):
        link_features[0, link] = _log_feature(np.float32(math.log(snr64[link])))
    return user_features, server_features, link_features


# --- the network ----------------------------------------------------------------------------


@_kernel
def _leaky(value, slope):
    """LeakyReLU in float32: value where > 0, else slope * value."""
    return value if value > _F32_ZERO else value * slope


@_kernel
def _dense(inputs, weight_t, bias, out, row, width):
    """out[row, :] = inputs[:width] @ weight_t[:width] + bias: one row of a Linear, ``weight_t``
    [In, Out] (the transposed torch weight, so the inner loop runs along contiguous outputs)."""
    outputs = weight_t.shape[1]
    for o in range(outputs):
        out[row, o] = bias[o]
    for k in range(width):
        value = inputs[k]
        for o in range(outputs):
            out[row, o] += value * weight_t[k, o]


@_kernel
def _encode(node_features, weight1_t, bias1, weight2_t, bias2, slope, nodes, first):
    """:class:`~.model.NodeEncoder` of ``node_features`` [T, F] into rows ``first``.. of ``nodes`` [N, H]."""
    hidden = np.empty((1, weight1_t.shape[1]), np.float32)
    for row in range(node_features.shape[0]):
        _dense(node_features[row], weight1_t, bias1, hidden, 0, weight1_t.shape[0])
        for o in range(hidden.shape[1]):
            hidden[0, o] = _leaky(hidden[0, o], slope)
        _dense(hidden[0], weight2_t, bias2, nodes, first + row, weight2_t.shape[0])


@_kernel
def _attention_weight(logit, slope):
    """exp(LeakyReLU(logit)) clamped to +-LOGIT_BOUND first (:func:`.model.attention_weights`)."""
    value = _leaky(logit, slope)
    if value < -_F32_LOGIT_BOUND:
        value = -_F32_LOGIT_BOUND
    elif value > _F32_LOGIT_BOUND:
        value = _F32_LOGIT_BOUND
    return np.float32(math.exp(value))


@_kernel
def _pool(nodes, link_logits, link_user, link_server, by_server, users, score_t, slope):
    """The attention pooling of a :class:`~.model.BipartiteAttention` round: ``nodes`` [N, H],
    this round's ``link_logits`` [2, E] (user side, server side; link order) and its score
    weights ``score_t`` [H, 2] → [N, H] each node's attention-weighted mean of its neighbours.

    Every user pools its servers in link order, every server its users in ``by_server``
    order, as the block-sparse product does; weights exp(LeakyReLU(a x_t + b x_n + w e)),
    pooled / max(total weight, 1e-30) (0 for a node without links)."""
    count, width = nodes.shape
    links = link_user.shape[0]
    target = np.empty(count, np.float32)
    source = np.empty(count, np.float32)
    for node in range(count):
        a, b = _F32_ZERO, _F32_ZERO
        for k in range(width):
            a += nodes[node, k] * score_t[k, 0]
            b += nodes[node, k] * score_t[k, 1]
        target[node], source[node] = a, b
    pooled = np.zeros((count, width), np.float32)
    total = np.zeros(count, np.float32)
    for link in range(links):
        user, server = link_user[link], users + link_server[link]
        weight = _attention_weight(target[user] + source[server] + link_logits[0, link], slope)
        total[user] += weight
        for k in range(width):
            pooled[user, k] += weight * nodes[server, k]
    for position in range(links):
        link = by_server[position]
        user, server = link_user[link], users + link_server[link]
        weight = _attention_weight(target[server] + source[user] + link_logits[1, link], slope)
        total[server] += weight
        for k in range(width):
            pooled[server, k] += weight * nodes[user, k]
    for node in range(count):
        share = total[node] if total[node] > _F32_TOTAL_FLOOR else _F32_TOTAL_FLOOR
        for k in range(width):
            pooled[node, k] = pooled[node, k] / share
    return pooled


@_kernel
def _round(
    nodes, link_logits, link_user, link_server, by_server, users, score_t, update1_t, update1_b, update2_t, update2_b,
    norm_w, norm_b, slope,
):  # fmt: skip
    """One :class:`~.model.BipartiteAttention` round (no link messages): ``nodes`` [N, H] and
    this round's ``link_logits`` [2, E] → new [N, H]: :func:`_pool`, then
    LayerNorm(x + update([x, pooled, type]))."""
    count, width = nodes.shape
    pooled = _pool(nodes, link_logits, link_user, link_server, by_server, users, score_t, slope)
    out = np.empty((count, width), np.float32)
    joined = np.empty(2 * width + 1, np.float32)
    hidden = np.empty((1, update1_t.shape[1]), np.float32)
    update = np.empty((1, width), np.float32)
    inverse_width = np.float32(1.0 / width)
    for node in range(count):
        for k in range(width):
            joined[k] = nodes[node, k]
            joined[width + k] = pooled[node, k]
        joined[2 * width] = _F32_ZERO if node < users else _F32_ONE
        _dense(joined, update1_t, update1_b, hidden, 0, 2 * width + 1)
        for o in range(hidden.shape[1]):
            hidden[0, o] = _leaky(hidden[0, o], slope)
        _dense(hidden[0], update2_t, update2_b, update, 0, hidden.shape[1])
        mean = _F32_ZERO
        for k in range(width):
            update[0, k] += nodes[node, k]
            mean += update[0, k]
        mean *= inverse_width
        variance = _F32_ZERO
        for k in range(width):
            centred = update[0, k] - mean
            variance += centred * centred
        variance *= inverse_width
        scale = _F32_ONE / np.float32(math.sqrt(variance + _F32_NORM_EPS))
        for k in range(width):
            out[node, k] = (update[0, k] - mean) * scale * norm_w[k] + norm_b[k]
    return out


@_kernel
def _link_rows(inputs, weight, bias):
    """[In, E] feature-major rows → [Out, E]: weight [Out, In] @ inputs + bias, summed over
    inputs in order, every inner loop along contiguous links."""
    outputs, links = weight.shape[0], inputs.shape[1]
    out = np.empty((outputs, links), np.float32)
    for o in range(outputs):
        row = out[o]
        for link in range(links):
            row[link] = bias[o]
        for k in range(weight.shape[1]):
            coefficient, values = weight[o, k], inputs[k]
            for link in range(links):
                row[link] += coefficient * values[link]
    return out


@_kernel
def _head_links(table, link_features, link_user, link_server, users, head_link_w, head_out_w, head_out_b, slope):
    """The per-link part of :class:`~.model.LinkHead`: ``table`` [N, 2 hh] (every node's user
    part and server part of the hidden layer), ``link_features`` [Fe, E] → [3, E] (offload,
    power, cpu): each link's two parts gathered, plus its own part, LeakyReLU, the output layer."""
    half, links = head_link_w.shape[0], link_user.shape[0]
    columns = table.T.copy()
    hidden = np.empty((half, links), np.float32)
    for k in range(half):
        user_part, server_part, row = columns[k], columns[half + k], hidden[k]
        for link in range(links):
            row[link] = user_part[link_user[link]] + server_part[users + link_server[link]]
    own = _link_rows(link_features, head_link_w, np.zeros(half, np.float32))
    for k in range(half):
        row, extra = hidden[k], own[k]
        for link in range(links):
            row[link] = _leaky(row[link] + extra[link], slope)
    return _link_rows(hidden, head_out_w, head_out_b)


@_kernel
def _network(
    user_features, server_features, link_features, link_user, link_server, by_server,
    encode_user, encode_server, link_score_w, link_score_b, rounds, head_nodes_t, head_nodes_b, head_link_w,
    head_out_w, head_out_b, local_w, local_b, slope,
):  # fmt: skip
    """:meth:`~.model.LOGNN.forward` after the features (float32 from :func:`_regime_features`
    or :func:`_minimal_features`) → (scores [3, E]: offload, power, cpu; local [U]), float64
    holding the float32 results exactly. ``encode_*``: (W1ᵀ, b1, W2ᵀ, b2); ``rounds``: per round
    (scoreᵀ [H, 2], update W1ᵀ, b1, W2ᵀ, b2, norm weight, norm bias); ``head_nodes_t``
    transposed ([In, Out]); the link-level weights as torch holds them ([Out, In])."""
    users, servers = user_features.shape[0], server_features.shape[0]
    width = encode_user[2].shape[1]
    nodes = np.empty((users + servers, width), np.float32)
    _encode(user_features, encode_user[0], encode_user[1], encode_user[2], encode_user[3], slope, nodes, 0)
    _encode(
        server_features, encode_server[0], encode_server[1], encode_server[2], encode_server[3], slope, nodes, users
    )

    # Every round's link logit terms: row 2 r the user side, 2 r + 1 the server side. Link
    # quantities are feature-major [D, E], so every inner loop runs along contiguous links.
    link_logits = _link_rows(link_features, link_score_w, link_score_b)
    for index in range(len(rounds)):
        weights = rounds[index]
        nodes = _round(
            nodes, link_logits[2 * index : 2 * index + 2], link_user, link_server, by_server, users,
            weights[0], weights[1], weights[2], weights[3], weights[4], weights[5], weights[6], slope,
        )  # fmt: skip

    # The head: every node's user part and server part of the hidden layer ([N, 2 hh], as
    # one Linear), then per link.
    half = head_link_w.shape[0]
    table = np.empty((users + servers, 2 * half), np.float32)
    for node in range(users + servers):
        _dense(nodes[node], head_nodes_t, head_nodes_b, table, node, width)
    outputs = _head_links(
        table, link_features, link_user, link_server, users, head_link_w, head_out_w, head_out_b, slope
    )
    local = np.empty(users, np.float32)
    for user in range(users):
        value = local_b
        for k in range(width):
            value += nodes[user, k] * local_w[k]
        local[user] = value
    # float64 here (exact), so the scores need no cast outside.
    return outputs.astype(np.float64), local.astype(np.float64)


# --- the engine -----------------------------------------------------------------------------


def _weights(tensor: torch.Tensor, transpose: bool = False) -> np.ndarray:
    values = tensor.detach().to("cpu", torch.float32)
    return np.ascontiguousarray((values.T if transpose else values).numpy())


def _linear(layer: nn.Linear) -> tuple[np.ndarray, np.ndarray]:
    return _weights(layer.weight, transpose=True), _weights(layer.bias)


def _array(tensor: torch.Tensor, dtype: type) -> np.ndarray:
    """A tensor's values on the CPU as a contiguous array of ``dtype`` (a view where it already is one).
    A value beyond float32 becomes inf, as torch's cast makes it, without a warning."""
    with np.errstate(over="ignore"):
        return np.ascontiguousarray(tensor.detach().cpu().numpy(), dtype=dtype)


_FLOATS = ("task_size", "cpu", "local_cpu", "gain", "bandwidth", "noise_power", "cycles_per_bit", "p_max")
_INDICES = (
    "link_user", "link_server", "user_scenario", "server_scenario", "link_scenario", "user_offsets", "server_offsets",
)  # fmt: skip


class _Inputs:
    """A batch as the kernels read it: its float fields as float32 arrays (the model's input
    dtype, as :func:`~service.core.postprocess.link_scores` casts them), its indices as int64,
    and the CSR structures of :func:`_graph`. Built per call, so one engine serves any threads."""

    def __init__(self, canonical: Batch) -> None:
        self.floats = {name: _array(getattr(canonical, name), np.float32) for name in _FLOATS}
        self.index = {name: _array(getattr(canonical, name), np.int64) for name in _INDICES}
        self.user_rows, self.server_rows, self.by_server = _graph(
            self.index["link_user"], self.index["link_server"], canonical.num_users, canonical.num_servers
        )


class CompiledForward:
    """A LOGNN's forward pass in numba kernels, for inference on the CPU.

    Built once per model (``CompiledForward(model)``; raises ValueError for a config that
    :func:`supports` refuses). :meth:`scores` has the contract of
    :func:`service.core.postprocess.link_scores`: a canonical-unit batch (any float dtype, cast
    to float32 as the model's input is) → :class:`~.model.LinkOutputs` as float64 CPU tensors.
    The parameters are copied at construction: a model trained further afterwards needs a new
    engine. :meth:`warm_up` compiles the kernels (or loads them from numba's disk cache).

    From ``torch_layers_from`` nodes (users + servers) on, the per-node dense layers (encoders,
    round updates, LayerNorm, the head's node part) run as torch matrix products on a private
    copy of the model, whose sgemm beats these loops once the layers are big, while every
    per-link stage (features, attention pooling, the head's link part) stays compiled: the
    fastest of both at every size (docs/BENCHMARKS.md, "Forward pass").
    """

    def __init__(self, model: LOGNN, torch_layers_from: int = TORCH_LAYERS_FROM) -> None:
        config = model.config
        if not supports(config):
            raise ValueError(f"the compiled forward does not cover this config: {config}")
        self.config = config
        self.torch_layers_from = torch_layers_from
        self._layers = copy.deepcopy(model).to("cpu", torch.float32).eval().requires_grad_(False)
        self.slope = np.float32(config.negative_slope)

        def encoder(module: NodeEncoder) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
            return (*_linear(cast(nn.Linear, module.net[0])), *_linear(cast(nn.Linear, module.net[2])))

        def attention(module: BipartiteAttention) -> tuple[np.ndarray, ...]:
            return (
                _weights(module.score.weight, transpose=True),
                *_linear(cast(nn.Linear, module.update[0])),
                *_linear(cast(nn.Linear, module.update[2])),
                _weights(module.norm.weight),
                _weights(module.norm.bias),
            )

        self.encode_user = encoder(model.encode_user)
        self.encode_server = encoder(model.encode_server)
        self.link_score = _weights(model.link_score.weight), _weights(model.link_score.bias)
        self.rounds = tuple(attention(cast(BipartiteAttention, module)) for module in model.rounds)
        self.head_nodes = _linear(model.head.from_nodes)
        self.head_link = _weights(model.head.from_link.weight)
        self.head_out = _weights(model.head.out.weight), _weights(model.head.out.bias)
        self.local_w = _weights(model.local_head.weight[0])
        self.local_b = np.float32(model.local_head.bias.detach().to("cpu", torch.float32)[0])

    def features(self, canonical: Batch) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(user [U, Fu], server [S, Fs], link [Fe, E]) float32: :func:`service.core.model.features`
        of ``canonical`` cast to float32, its node features transposed (a row per node)."""
        return self._features(_Inputs(canonical))

    def _features(self, inputs: _Inputs) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        floats, index = inputs.floats, inputs.index
        offsets = index["user_offsets"], index["server_offsets"]
        if self.config.features == "minimal":
            return _minimal_features(
                floats["task_size"], floats["cpu"], floats["local_cpu"], floats["gain"], index["user_scenario"],
                index["server_scenario"], index["link_scenario"], floats["bandwidth"], floats["noise_power"],
                floats["cycles_per_bit"], floats["p_max"], *offsets,
            )  # fmt: skip
        return _regime_features(inputs)

    def scores(self, canonical: Batch) -> LinkOutputs:
        """The model's :class:`~.model.LinkOutputs` of a canonical-unit batch, float64 on the CPU."""
        inputs = _Inputs(canonical)
        user, server, link = self._features(inputs)
        index = inputs.index
        if canonical.num_users + canonical.num_servers >= self.torch_layers_from:
            return self._with_torch_layers(user, server, link, inputs)
        scores, local = _network(
            user, server, link, index["link_user"], index["link_server"], inputs.by_server,
            self.encode_user, self.encode_server, *self.link_score, self.rounds, *self.head_nodes,
            self.head_link, *self.head_out, self.local_w, self.local_b, self.slope,
        )  # fmt: skip
        offload, power, cpu = torch.from_numpy(scores)
        return LinkOutputs(offload, power, cpu, torch.from_numpy(local))

    def _with_torch_layers(
        self, user: np.ndarray, server: np.ndarray, link: np.ndarray, inputs: _Inputs
    ) -> LinkOutputs:
        """The network with its per-node dense layers as torch products (see the class docstring)."""
        model, index = self._layers, inputs.index
        users = user.shape[0]
        with torch.no_grad():
            nodes = torch.cat(
                [model.encode_user.net(torch.from_numpy(user)), model.encode_server.net(torch.from_numpy(server))]
            )
            kind = torch.ones(nodes.shape[0], 1)
            kind[:users] = 0.0
            link_logits = _link_rows(link, *self.link_score)
            for number, module in enumerate(model.rounds):
                attention = cast(BipartiteAttention, module)
                pooled = _pool(
                    nodes.numpy(), link_logits[2 * number : 2 * number + 2], index["link_user"], index["link_server"],
                    inputs.by_server, users, self.rounds[number][0], self.slope,
                )  # fmt: skip
                joined = torch.cat([nodes, torch.from_numpy(pooled), kind], dim=1)
                nodes = attention.norm(nodes + attention.update(joined)).contiguous()
            table = np.ascontiguousarray(model.head.from_nodes(nodes).numpy())
            outputs = _head_links(
                table, link, index["link_user"], index["link_server"], users, self.head_link, *self.head_out, self.slope
            )
            local = model.local_head(nodes[:users]).squeeze(1)
        scores = [torch.from_numpy(values) for values in outputs]
        return LinkOutputs(*(values.to(torch.float64) for values in (*scores, local)))

    def warm_up(self) -> None:
        """Compile the kernels (or load them from the disk cache) on a tiny batch, both ways
        (all compiled, and with the big batches' torch layers)."""
        from .problem.types import Params, Scenario

        cell = Scenario.from_links([1.0, 0.5], [1.0], [0], [0], [1.0], Params(1.0, 1.0, 1.0, 1.0), [0.0, 1.0])
        self.scores(cell.as_batch())
        inputs = _Inputs(cell.as_batch())
        self._with_torch_layers(*self._features(inputs), inputs)
