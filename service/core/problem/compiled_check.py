"""The exact check of one scenario's answer (:func:`.feasibility.checked_report`), compiled
(numba) for the CPU, for the answers that pass it.

The torch version issues about 150 tensor operations per answer (nine :func:`.objective.scaled`
chains of frexp, products and two ldexps each, the constraint sums, a boolean test per
constraint): at the sizes served, that per-operation overhead, not the arithmetic, is its
cost (1.8 ms at 90 x 30 dense). These kernels do the same arithmetic in two compiled passes,
in the same order, so they return the same bits:

- :func:`_constraints_and_sinr`: the constraint sums of ``checked_report`` (each user's shares
  and powers, each server's CPU, each in link order as ``segment_sum`` adds them) tested
  against the same tolerances, and every link's SINR by
  :func:`.objective.exact_user_delays`: the interference of :func:`.objective.others_at_server`
  (the server's loudest link summed from the others, the rest as total minus own), the
  quotient formed from mantissas and exponents (:func:`_scaled`);
- torch's own ``log1p`` of those SINRs (libm's rounds the last bit differently on about 1 %
  of values, and the delays must be the torch check's bits);
- :func:`_user_delays`: every link's transmission and computing delay and every local delay,
  mantissas and exponents apart, summed into their users in link order.

Only an answer that passes every test takes this path: an answer that breaks a constraint, or
has a non-finite delay, is checked again by the torch version, which names what it breaks. So
the messages, and the verdict on every answer, are the torch version's; a passing answer's
delays are its bits too (tests/service/core/problem/test_compiled_check.py compares them on
random cells of every family). The first call compiles (about 2 s, cached on disk in
``__pycache__`` when writable).
"""

from __future__ import annotations

import math

import numba
import numpy as np
import torch

from .compiled_moves import kernel_array
from .physics import LN2
from .types import Allocation, Scenario

_kernel = numba.njit(cache=True, error_model="numpy", nogil=True)


@_kernel
def _ldexp(mantissa, exponent):
    """mantissa x 2^exponent in two halves: :func:`.objective._ldexp` (floor division)."""
    half = exponent // 2
    return math.ldexp(math.ldexp(mantissa, half), exponent - half)


# The smallest normal float64. A product or quotient whose every intermediate is a normal
# float64 rounds exactly as its mantissas' product does (rounding commutes with scaling by
# powers of two there), so :func:`.objective.scaled`'s result is then the plain arithmetic's.
_NORMAL = 2.2250738585072014e-308


@_kernel
def _normal(value):
    return math.isfinite(value) and abs(value) >= _NORMAL


@_kernel
def _scaled(value, factor_a, factor_b, divisor_a, divisor_b):
    """value x factor_a x factor_b / (divisor_a x divisor_b) as :func:`.objective.scaled`
    forms it: mantissas multiplied and divided in this order, exponents summed (the plain
    products and quotients where every intermediate is normal: the same bits, faster)."""
    first = value * factor_a
    second = first * factor_b
    third = second / divisor_a
    plain = third / divisor_b
    if _normal(first) and _normal(second) and _normal(third) and _normal(plain):
        return plain
    if value == 0 and _normal(factor_a) and _normal(factor_b) and _normal(divisor_a) and _normal(divisor_b):
        return 0.0
    mantissa, exponent = math.frexp(value)
    m, e = math.frexp(factor_a)
    mantissa, exponent = mantissa * m, exponent + e
    m, e = math.frexp(factor_b)
    mantissa, exponent = mantissa * m, exponent + e
    m, e = math.frexp(divisor_a)
    mantissa, exponent = mantissa / m, exponent - e
    m, e = math.frexp(divisor_b)
    mantissa, exponent = mantissa / m, exponent - e
    return _ldexp(mantissa, exponent)


@_kernel
def _scaled_one(value, factor, divisor):
    """value x factor / divisor as :func:`.objective.scaled` forms it with one of each (the
    plain arithmetic where every intermediate is normal, as :func:`_scaled`)."""
    first = value * factor
    plain = first / divisor
    if _normal(first) and _normal(plain):
        return plain
    if value == 0 and _normal(factor) and _normal(divisor):
        return 0.0
    mantissa, exponent = math.frexp(value)
    m, e = math.frexp(factor)
    mantissa, exponent = mantissa * m, exponent + e
    m, e = math.frexp(divisor)
    mantissa, exponent = mantissa / m, exponent - e
    return _ldexp(mantissa, exponent)


@_kernel
def _scaled_cpu(share, cycles_per_bit, task, speed):
    """share x c x d / speed as :func:`.objective.scaled` forms it (two factors, one divisor;
    the plain arithmetic where every intermediate is normal, as :func:`_scaled`)."""
    first = share * cycles_per_bit
    second = first * task
    plain = second / speed
    if _normal(first) and _normal(second) and _normal(plain):
        return plain
    if share == 0 and _normal(cycles_per_bit) and _normal(task) and _normal(speed):
        return 0.0
    mantissa, exponent = math.frexp(share)
    m, e = math.frexp(cycles_per_bit)
    mantissa, exponent = mantissa * m, exponent + e
    m, e = math.frexp(task)
    mantissa, exponent = mantissa * m, exponent + e
    m, e = math.frexp(speed)
    mantissa, exponent = mantissa / m, exponent - e
    return _ldexp(mantissa, exponent)


@_kernel
def _share_delay(share, delay, speed):
    """:func:`.objective._exact_share_delay`: ``delay`` where share and speed are > 0, +inf
    where the share has no speed, 0 without a share."""
    if share > 0:
        return delay if speed > 0 else math.inf
    return 0.0


@_kernel
def _constraints_and_sinr(
    link_user, link_server, gain, cpu, local_cpu, p_max, noise_power, offload, power, cpu_share, local_offload, tol
):
    """(passes, sinr [E]) for one scenario: ``passes`` when every value is finite and >= 0,
    every user's shares sum to 1 within ``tol``, its powers to at most p_max (1 + tol), no
    device without a CPU has a local share and every server's CPU sums to at most
    f_j (1 + tol), exactly as :func:`.feasibility.checked_report` tests them; ``sinr`` the
    links' received-power ratios of :func:`.objective.exact_user_delays` (valid when passing).

    Shapes: ``link_user``, ``link_server``, ``gain``, ``offload``, ``power``, ``cpu_share``
    [E]; ``cpu`` [S]; ``local_cpu``, ``local_offload`` [U]; ``p_max``, ``noise_power``,
    ``tol`` floats."""
    users, servers, links = local_cpu.shape[0], cpu.shape[0], gain.shape[0]
    sinr = np.empty(links, np.float64)
    for values in (offload, power, cpu_share, local_offload):
        for k in range(values.shape[0]):
            value = values[k]
            if not (math.isfinite(value) and value >= 0):
                return False, sinr
    offload_sum = np.zeros(users, np.float64)
    power_sum = np.zeros(users, np.float64)
    cpu_sum = np.zeros(servers, np.float64)
    total = np.zeros(servers, np.float64)
    loudest = np.full(servers, -1, np.int64)
    received = np.empty(links, np.float64)
    for link in range(links):
        user, server = link_user[link], link_server[link]
        offload_sum[user] += offload[link]
        power_sum[user] += power[link]
        cpu_sum[server] += cpu_share[link]
        received[link] = power[link] * gain[link]
        total[server] += received[link]
        top = loudest[server]
        if top < 0 or received[link] > received[top]:
            loudest[server] = link
    bound = p_max * (1 + tol)
    for user in range(users):
        if not (abs(offload_sum[user] + local_offload[user] - 1) <= tol):
            return False, sinr
        if local_offload[user] > 0 and local_cpu[user] <= 0:
            return False, sinr
        if power_sum[user] > bound:
            return False, sinr
    for server in range(servers):
        if cpu_sum[server] > cpu[server] * (1 + tol):
            return False, sinr
    quiet = np.zeros(servers, np.float64)
    for link in range(links):
        server = link_server[link]
        if loudest[server] != link:
            quiet[server] += received[link]
    for link in range(links):
        server = link_server[link]
        if loudest[server] == link:
            others = quiet[server]
        else:
            others = total[server] - received[link]
            if others < 0.0:
                others = 0.0
        sinr[link] = _scaled_one(power[link], gain[link], others + noise_power)
    return True, sinr


@_kernel
def _user_delays(link_user, task, local_cpu, bandwidth, cycles_per_bit, offload, cpu_share, local_offload, log_term):
    """(transmission [U], computing [U]) of :func:`.objective.exact_user_delays` for one
    scenario, with the links' ``log_term`` [E] = ln(1 + SINR) given (torch's log1p); local
    computing counted in ``computing``. Shapes as :func:`_constraints_and_sinr`."""
    users, links = task.shape[0], offload.shape[0]
    transmission = np.zeros(users, np.float64)
    computing = np.zeros(users, np.float64)
    for link in range(links):
        user, share = link_user[link], offload[link]
        if not share > 0:
            transmission[user] += 0.0  # no share, no delay (the sums keep torch's order)
            computing[user] += 0.0
            continue
        own = task[user]
        sent = _scaled(share, own, LN2, bandwidth, log_term[link])
        transmission[user] += _share_delay(share, sent, log_term[link])
        worked = _scaled_cpu(share, cycles_per_bit, own, cpu_share[link])
        computing[user] += _share_delay(share, worked, cpu_share[link])
    for user in range(users):
        share = local_offload[user]
        local = _scaled_cpu(share, cycles_per_bit, task[user], local_cpu[user])
        computing[user] += _share_delay(share, local, local_cpu[user])
    return transmission, computing


def passing_delays(scenario: Scenario, allocation: Allocation, tol: float) -> tuple[torch.Tensor, torch.Tensor] | None:
    """(transmission [N], computing [N]) float64: the exact per-user delays of a float64
    ``allocation`` whose shapes fit ``scenario``, when it passes every constraint of
    :func:`.feasibility.checked_report` with a finite delay; None when it fails any of them
    (the caller then runs the torch check, which names the failures)."""
    params = scenario.params
    link_user = kernel_array(scenario.link_user, np.int64)
    link_server = kernel_array(scenario.link_server, np.int64)
    gain = kernel_array(scenario.gain, np.float64)
    offload = kernel_array(allocation.offload, np.float64)
    power = kernel_array(allocation.power, np.float64)
    cpu_share = kernel_array(allocation.cpu_share, np.float64)
    local_offload = kernel_array(allocation.local_offload, np.float64)
    local_cpu = kernel_array(scenario.local_cpu, np.float64)
    passes, sinr = _constraints_and_sinr(
        link_user,
        link_server,
        gain,
        kernel_array(scenario.cpu, np.float64),
        local_cpu,
        float(params.p_max),
        float(params.noise_power),
        offload,
        power,
        cpu_share,
        local_offload,
        tol,
    )
    if not passes:
        return None
    log_term = torch.log1p(torch.from_numpy(sinr)).numpy()
    transmission, computing = _user_delays(
        link_user,
        kernel_array(scenario.task_size, np.float64),
        local_cpu,
        float(params.bandwidth),
        float(params.cycles_per_bit),
        offload,
        cpu_share,
        local_offload,
        log_term,
    )
    # A delay beyond float64 is expected here (the tensor check then names it): no warning.
    with np.errstate(over="ignore"):
        delay = transmission + computing
    if not bool(np.isfinite(delay).all()):
        return None
    return torch.from_numpy(transmission), torch.from_numpy(computing)
