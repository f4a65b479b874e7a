"""The power control of one server's members (:func:`.power.server_power_control`), compiled
(numba) for the CPU.

A search that prices thousands of candidate groups (:mod:`service.solvers.compiled_search`)
cannot afford a dozen tensor operations per step of each: this kernel runs the same iteration
for ONE group in a single compiled loop, with the same starts (every member at the weakest
member's full-power level, full power, and an optional initial power), the same Adam-style
normalised steps on the same analytic gradient, the same step schedule and the same
best-iterate rule, so its fractions and delay equal the torch version's up to float noise
(tests/service/core/problem/test_compiled_power.py). Delays are power.py's, in its float order
(:func:`.physics.scaled_delay`, its nats kept for the gradient). The first call compiles
(about 1 s, cached on disk in ``__pycache__`` when writable).
"""

from __future__ import annotations

import math

import numpy as np

from .compiled_moves import _kernel
from .power import _LOG_FLOOR

# Adam's moment decays and the weights of the new gradient (written out: 1 - 0.8 is not 0.2
# in floats), its denominator's epsilon, the first step and its decay per step: the constants
# of power.server_power_control.
_MOMENT_DECAY = 0.8
_MOMENT_WEIGHT = 0.2
_SECOND_DECAY = 0.95
_SECOND_WEIGHT = 0.05
_EPSILON = 1e-12
_FIRST_STEP = 0.5
_STEP_DECAY = 0.93


@_kernel
def _delay_and_gradient(bits, received, gradient, others, weight):
    """Transmission delay of the group at received SNRs ``received`` [K] (noise 1); writes its
    gradient in log ``received`` to ``gradient`` [K] (non-finite entries 0), as
    power._group_delay_and_gradient. ``others`` and ``weight`` [K] are scratch."""
    count = received.shape[0]
    top = 0
    total = 0.0
    for k in range(count):
        total += received[k]
        if received[k] > received[top]:
            top = k
    rest = 0.0
    for k in range(count):
        if k != top:
            rest += received[k]
    delay = 0.0
    shared = 0.0
    for k in range(count):
        # power.exclusive_sum: the loudest member split off, so no loud member is subtracted.
        interference = rest if k == top else received[top] + max(rest - received[k], 0.0)
        others[k] = interference + 1.0
        member_nats = math.log1p(received[k] / others[k])
        # physics.scaled_delay, its nats kept for the gradient (as in power.py).
        per_member = bits[k] / member_nats
        weight[k] = per_member / member_nats
        shared += weight[k] * received[k] / others[k]
        delay += per_member
    shared /= 1.0 + total
    for k in range(count):
        value = received[k] * (shared - weight[k] / others[k])
        gradient[k] = value if math.isfinite(value) else 0.0
    return delay


@_kernel
def _controlled_start(bits, log_cap, log_received, steps, best_log, scratch):
    """Run the steps from one start (``log_received`` [K], overwritten); the best iterate's
    delay, its log received SNRs written to ``best_log`` [K]. ``scratch`` is [6, K]."""
    received, gradient, others, weight, moment, second = (
        scratch[0],
        scratch[1],
        scratch[2],
        scratch[3],
        scratch[4],
        scratch[5],
    )
    count = bits.shape[0]
    moment[:] = 0.0
    second[:] = 0.0
    best_delay = math.inf
    best_log[:] = log_received
    step_size = _FIRST_STEP
    for step in range(steps + 1):
        for k in range(count):
            received[k] = math.exp(log_received[k])
        delay = _delay_and_gradient(bits, received, gradient, others, weight)
        if delay < best_delay:
            best_delay = delay
            best_log[:] = log_received
        if step == steps:
            break
        scale = step_size / (1.0 - _MOMENT_DECAY ** (step + 1))
        correction = 1.0 - _SECOND_DECAY ** (step + 1)
        for k in range(count):
            moment[k] = moment[k] * _MOMENT_DECAY + _MOMENT_WEIGHT * gradient[k]
            second[k] = second[k] * _SECOND_DECAY + _SECOND_WEIGHT * gradient[k] * gradient[k]
            denominator = math.sqrt(second[k] / correction) + _EPSILON
            stepped = max(log_received[k] - scale * moment[k] / denominator, _LOG_FLOOR)
            log_received[k] = min(stepped, log_cap[k])
        step_size *= _STEP_DECAY
    return best_delay


@_kernel
def group_power(bits, snr, steps, initial, fraction):
    """Transmission delay of one group sharing a band (canonical units: noise 1, p_max 1)
    under power control; each member's power as a fraction of p_max is written to
    ``fraction`` [K].

    ``bits`` [K] are the members' scaled bits (:func:`.physics.scaled_bits`), ``snr`` [K] their
    full-power SNRs, ``initial`` [K] fractions of p_max for a third start (an empty array: none).
    An empty group's delay is 0."""
    count = bits.shape[0]
    if count == 0:
        return 0.0
    # One allocation for every work array: a search prices thousands of small groups.
    scratch = np.empty((9, count))
    log_cap, start_log, best_log = scratch[6], scratch[7], scratch[8]
    weakest = math.inf
    for k in range(count):
        log_cap[k] = math.log(max(snr[k], 1e-300))
        weakest = min(weakest, snr[k])
    starts = 3 if initial.shape[0] == count else 2
    best_delay = math.inf
    for start in range(starts):
        for k in range(count):
            if start == 0:
                level = weakest
            elif start == 1:
                level = snr[k]
            else:
                share = 0.0 if math.isnan(initial[k]) else min(max(initial[k], 0.0), 1.0)
                level = share * snr[k]
            start_log[k] = min(max(math.log(max(level, 1e-300)), _LOG_FLOOR), log_cap[k])
        delay = _controlled_start(bits, log_cap, start_log, steps, best_log, scratch[:6])
        # The first start among equals, as torch's min over the starts.
        if start == 0 or delay < best_delay:
            best_delay = delay
            for k in range(count):
                fraction[k] = min(math.exp(best_log[k] - log_cap[k]), 1.0)
    return best_delay
