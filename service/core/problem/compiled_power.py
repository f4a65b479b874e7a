"""Per-server power control of :func:`.power.server_power_control`, compiled (numba) for the CPU.

The torch version runs a few dozen tensor operations per step over all groups at once; at the
sizes the ``power-control`` pipeline serves (tens to thousands of members), that per-operation
overhead, not the arithmetic, is its cost (0.3 ms a step at 90 x 30, 1 ms at 3000 x 1000).
This kernel runs the same iteration group by group in one compiled pass: the same starts,
the same Adam-style steps on the same analytic gradient in log space, the same step schedule,
the best iterate of any start kept. Groups are independent and every step of a group reads
only its own members, so looping over groups changes nothing but the order of the sums
(float noise). The torch version stays the reference its tests compare this one with, and the
solver of the local search.
"""

from __future__ import annotations

import math

import numba
import numpy as np
import torch

from .physics import scaled_bits

_kernel = numba.njit(cache=True, error_model="numpy", nogil=True)

# The schedule of :func:`.power.server_power_control`: first step, its decay, Adam's betas.
FIRST_STEP = 0.5
STEP_DECAY = 0.93
MOMENT_DECAY = 0.8
SECOND_DECAY = 0.95
DENOMINATOR_EPS = 1e-12


@_kernel
def _group_delay_and_gradient(bits, received, members, gradient):
    """The transmission delay of one group at received SNRs ``received`` (noise 1), and its
    gradient in log received written to ``gradient``: :func:`.power._group_delay_and_gradient`
    for the members ``members``, interference by :func:`.power.exclusive_sum` (the loudest
    member split off, so no loud member is ever subtracted from a total)."""
    top, total = -1, 0.0
    for k in members:
        total += received[k]
        if top < 0 or received[k] > received[top]:
            top = k
    rest = 0.0
    for k in members:
        if k != top:
            rest += received[k]
    delay, shared = 0.0, 0.0
    for k in members:
        others = (rest if k == top else received[top] + max(rest - received[k], 0.0)) + 1.0
        member_nats = math.log1p(received[k] / others)
        per_member = bits[k] / member_nats
        delay += per_member
        weight = per_member / member_nats
        shared += weight * received[k] / others
        gradient[k] = weight / others
    shared /= 1.0 + total
    for k in members:
        value = received[k] * (shared - gradient[k])
        gradient[k] = value if math.isfinite(value) else 0.0
    return delay


@_kernel
def _control(bits, log_cap, starts, group_start, order, steps, log_floor):
    """(best log received [K], best delay [C]) over the rows of ``starts`` [S, K] (received
    SNRs), members ``order`` grouped by ``group_start`` (CSR), ``steps`` steps each; a group
    without members has delay 0, as a segment sum over nobody."""
    count, size = starts.shape
    groups = group_start.shape[0] - 1
    best_log = np.empty(size, np.float64)
    best_delay = np.full(groups, math.inf)
    log_received = np.empty(size, np.float64)
    candidate = np.empty(size, np.float64)
    received = np.empty(size, np.float64)
    gradient = np.empty(size, np.float64)
    moment = np.empty(size, np.float64)
    second = np.empty(size, np.float64)
    for group in range(groups):
        members = order[group_start[group] : group_start[group + 1]]
        for start in range(count):
            start_delay = math.inf
            for k in members:
                initial = math.log(max(starts[start, k], 1e-300))
                log_received[k] = min(max(initial, log_floor), log_cap[k])
                candidate[k] = log_received[k]
                moment[k], second[k] = 0.0, 0.0
            step_size = FIRST_STEP
            for step in range(steps + 1):
                for k in members:
                    received[k] = math.exp(log_received[k])
                delay = _group_delay_and_gradient(bits, received, members, gradient)
                if delay < start_delay:
                    start_delay = delay
                    for k in members:
                        candidate[k] = log_received[k]
                if step == steps:
                    break
                scale = step_size / (1 - MOMENT_DECAY ** (step + 1))
                for k in members:
                    moment[k] = MOMENT_DECAY * moment[k] + (1 - MOMENT_DECAY) * gradient[k]
                    second[k] = SECOND_DECAY * second[k] + (1 - SECOND_DECAY) * gradient[k] * gradient[k]
                    denominator = math.sqrt(second[k] / (1 - SECOND_DECAY ** (step + 1))) + DENOMINATOR_EPS
                    log_received[k] = min(max(log_received[k] - scale * moment[k] / denominator, log_floor), log_cap[k])
                step_size *= STEP_DECAY
            # The first start wins ties, as torch's min over the starts.
            if start_delay < best_delay[group] or start == 0:
                best_delay[group] = start_delay
                for k in members:
                    best_log[k] = candidate[k]
    return best_log, best_delay


def compiled_server_power_control(
    task_size: torch.Tensor,
    snr: torch.Tensor,
    group: torch.Tensor,
    num_groups: int,
    bandwidth: torch.Tensor | float,
    steps: int,
    initial: torch.Tensor | None,
    log_floor: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """(fraction of p_max [K], delay [C]): :func:`.power.server_power_control` with the same
    arguments (``log_floor`` its floor on log received SNRs), computed by the kernel."""
    weakest = torch.full((num_groups,), math.inf, dtype=snr.dtype).scatter_reduce(0, group, snr, "amin")
    starts = [weakest[group], snr]
    if initial is not None:
        starts.append(torch.nan_to_num(initial, nan=0.0).clamp(min=0.0, max=1.0) * snr)
    band = torch.as_tensor(bandwidth, dtype=snr.dtype).expand(num_groups)[group]
    log_cap = snr.clamp(min=1e-300).log()
    order = torch.argsort(group, stable=True)
    group_start = torch.zeros(num_groups + 1, dtype=torch.int64)
    group_start[1:] = torch.cumsum(torch.bincount(group, minlength=num_groups), 0)
    best_log, delay = _control(
        np.ascontiguousarray(scaled_bits(task_size, band).numpy()),
        np.ascontiguousarray(log_cap.numpy()),
        np.ascontiguousarray(torch.stack(starts).numpy()),
        group_start.numpy(),
        order.numpy(),
        steps,
        log_floor,
    )
    # Fractions from log differences, so a member held at its cap gets exactly p_max.
    fraction = (torch.from_numpy(best_log) - log_cap).exp().clamp(max=1.0)
    return fraction, torch.from_numpy(delay)
