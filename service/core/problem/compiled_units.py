"""The fast path of :func:`.units.normalise` and the scaling of :func:`.units.denormalise`,
compiled (numba) for the CPU.

Both are chains of :func:`.objective.scaled` (frexp, mantissa products, two ldexps) and
segment reductions: about 40 tensor operations for the normalisation, 20 for the way back,
whose per-operation overhead is their cost at the sizes served (0.7 and 0.45 ms at 90 x 30
dense). The kernels do the same arithmetic in the same order (mantissas multiplied and
divided in the order of ``scaled``'s arguments, exponents summed; segment sums in element
order), with no transcendental, so they return the same bits; the tensor versions stay as
the references the tests compare them with, and the robust normalisation (cells near
float64's edges) is unchanged.
"""

from __future__ import annotations

import math

import numba
import numpy as np
import torch

from .compiled_check import _ldexp, _normal, _scaled_one
from .compiled_moves import kernel_array
from .types import Batch

_kernel = numba.njit(cache=True, error_model="numpy", nogil=True)


@_kernel
def _divided_twice(value, first, second):
    """value / (first x second) as :func:`.objective.scaled` forms it with two divisors (the
    plain quotients where every intermediate is normal: the same bits, see :mod:`.compiled_check`)."""
    once = value / first
    plain = once / second
    if _normal(once) and _normal(plain):
        return plain
    if value == 0 and _normal(first) and _normal(second):
        return 0.0
    mantissa, exponent = math.frexp(value)
    m, e = math.frexp(first)
    mantissa, exponent = mantissa / m, exponent - e
    m, e = math.frexp(second)
    mantissa, exponent = mantissa / m, exponent - e
    return _ldexp(mantissa, exponent)


@_kernel
def _times_once(value, factor):
    """value x factor as :func:`.objective.scaled` forms it (plain where the product is normal)."""
    plain = value * factor
    if _normal(plain):
        return plain
    if value == 0 and _normal(factor):
        return 0.0
    mantissa, exponent = math.frexp(value)
    m, e = math.frexp(factor)
    return _ldexp(mantissa * m, exponent + e)


@_kernel
def _times_twice(value, first, second):
    """value x first x second as :func:`.objective.scaled` forms it (plain where every
    intermediate is normal)."""
    once = value * first
    plain = once * second
    if _normal(once) and _normal(plain):
        return plain
    if value == 0 and _normal(first) and _normal(second):
        return 0.0
    mantissa, exponent = math.frexp(value)
    m, e = math.frexp(first)
    mantissa, exponent = mantissa * m, exponent + e
    m, e = math.frexp(second)
    return _ldexp(mantissa * m, exponent + e)


@_kernel
def _representable(value, tiny):
    return math.isfinite(value) and value >= tiny


@_kernel
def _fast_canonical(
    task_size,
    cpu,
    local_cpu,
    gain,
    user_scenario,
    server_scenario,
    link_scenario,
    user_offsets,
    bandwidth,
    cycles_per_bit,
    p_max,
    noise_power,
    tiny,
    low,
    high,
):
    """(in range, task [U], task_peak [B], task_mean_ratio [B], cpu [S], local_cpu [U],
    gain [E]) of :func:`.units._fast_normalise`: the canonical values of :func:`.units._task_values`,
    :func:`.units._cpu_values` and :func:`.units._gain_values`, and whether the parameters are
    normal positive floats, every task > 0 and every canonical value (a local CPU of 0
    aside) within [``low``, ``high``]; the values are meaningful only when in range."""
    scenarios, users, servers, links = bandwidth.shape[0], task_size.shape[0], cpu.shape[0], gain.shape[0]
    task = np.empty(users, np.float64)
    peak = np.full(scenarios, -math.inf)
    mean_ratio = np.zeros(scenarios, np.float64)
    canonical_cpu = np.empty(servers, np.float64)
    local = np.empty(users, np.float64)
    canonical_gain = np.empty(links, np.float64)
    empty = (False, task, peak, mean_ratio, canonical_cpu, local, canonical_gain)
    for values in (bandwidth, cycles_per_bit, p_max, noise_power):
        for b in range(scenarios):
            if not _representable(values[b], tiny):
                return empty
    for user in range(users):
        if not task_size[user] > 0:
            return empty
        scenario = user_scenario[user]
        if task_size[user] > peak[scenario]:
            peak[scenario] = task_size[user]
    for b in range(scenarios):
        if not math.isfinite(peak[b]):
            peak[b] = 1.0  # a scenario without users
    ratio = np.empty(users, np.float64)
    for user in range(users):
        ratio[user] = task_size[user] / peak[user_scenario[user]]
        mean_ratio[user_scenario[user]] += ratio[user]
    for b in range(scenarios):
        count = user_offsets[b + 1] - user_offsets[b]
        mean_ratio[b] = mean_ratio[b] / float(count if count > 1 else 1)
    in_range = True
    for user in range(users):
        scenario = user_scenario[user]
        task[user] = ratio[user] / (2 * mean_ratio[scenario])
        local[user] = _divided_twice(local_cpu[user], cycles_per_bit[scenario], bandwidth[scenario])
        value = 1.0 if local_cpu[user] == 0 else local[user]
        in_range = in_range and task[user] >= low and task[user] <= high and value >= low and value <= high
    for server in range(servers):
        scenario = server_scenario[server]
        canonical_cpu[server] = _divided_twice(cpu[server], cycles_per_bit[scenario], bandwidth[scenario])
        value = canonical_cpu[server]
        in_range = in_range and value >= low and value <= high
    for link in range(links):
        scenario = link_scenario[link]
        canonical_gain[link] = _scaled_one(gain[link], p_max[scenario], noise_power[scenario])
        value = canonical_gain[link]
        in_range = in_range and value >= low and value <= high
    return in_range, task, peak, mean_ratio, canonical_cpu, local, canonical_gain


def fast_canonical_values(batch: Batch, tiny: float, low: float, high: float) -> tuple[torch.Tensor, ...] | None:
    """(task [U], task_peak [B], task_mean_ratio [B], cpu [S], local_cpu [U], gain [E]) of a
    float64 CPU ``batch`` when the fast path of :func:`.units.normalise` applies, else None."""
    in_range, *values = _fast_canonical(
        kernel_array(batch.task_size, np.float64),
        kernel_array(batch.cpu, np.float64),
        kernel_array(batch.local_cpu, np.float64),
        kernel_array(batch.gain, np.float64),
        kernel_array(batch.user_scenario, np.int64),
        kernel_array(batch.server_scenario, np.int64),
        kernel_array(batch.link_scenario, np.int64),
        kernel_array(batch.user_offsets, np.int64),
        kernel_array(batch.bandwidth, np.float64),
        kernel_array(batch.cycles_per_bit, np.float64),
        kernel_array(batch.p_max, np.float64),
        kernel_array(batch.noise_power, np.float64),
        tiny,
        low,
        high,
    )
    if not in_range:
        return None
    return tuple(torch.from_numpy(value) for value in values)


@_kernel
def _raw_units(power, cpu_share, link_scenario, p_max, cycles_per_bit, bandwidth):
    """(power [E'], cpu [E'], first lost power link, first lost cpu link): the canonical
    powers x p_max and CPU shares x c b of :func:`.units.denormalise`, and the first link
    (-1 if none) whose positive canonical value is 0 or not finite in raw units."""
    links = power.shape[0]
    raw_power = np.empty(links, np.float64)
    raw_cpu = np.empty(links, np.float64)
    lost_power, lost_cpu = -1, -1
    for link in range(links):
        scenario = link_scenario[link]
        raw_power[link] = _times_once(power[link], p_max[scenario])
        raw_cpu[link] = _times_twice(cpu_share[link], cycles_per_bit[scenario], bandwidth[scenario])
        if lost_power < 0 and power[link] > 0 and not (raw_power[link] > 0 and math.isfinite(raw_power[link])):
            lost_power = link
        if lost_cpu < 0 and cpu_share[link] > 0 and not (raw_cpu[link] > 0 and math.isfinite(raw_cpu[link])):
            lost_cpu = link
    return raw_power, raw_cpu, lost_power, lost_cpu


def raw_units(
    power: torch.Tensor,
    cpu_share: torch.Tensor,
    link_scenario: torch.Tensor,
    p_max: torch.Tensor,
    cycles_per_bit: torch.Tensor,
    bandwidth: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor, int | None, int | None]:
    """(power [E'], cpu [E'], first lost power link or None, first lost cpu link or None) of
    float64 canonical ``power`` and ``cpu_share`` [E'] (see :func:`_raw_units`)."""
    raw_power, raw_cpu, lost_power, lost_cpu = _raw_units(
        kernel_array(power, np.float64),
        kernel_array(cpu_share, np.float64),
        kernel_array(link_scenario, np.int64),
        kernel_array(p_max, np.float64),
        kernel_array(cycles_per_bit, np.float64),
        kernel_array(bandwidth, np.float64),
    )
    return (
        torch.from_numpy(raw_power),
        torch.from_numpy(raw_cpu),
        None if lost_power < 0 else int(lost_power),
        None if lost_cpu < 0 else int(lost_cpu),
    )
