"""Transmit power of a one-hot association, on edge lists.

With every task sent whole on one link (``choice`` [U], see :mod:`.types`), the servers
decouple: server j's transmission delay depends only on the powers of its own members, the
users whose chosen link ends at j. Everything here is therefore a reduction over *members*
keyed by their server (segment sums), linear in links and members, never N x M or padded.

Shapes: U users, S servers, E links of the batch; K members (users that do not compute
locally); C groups (independent bands) in :func:`server_power_control`.
"""

from __future__ import annotations

import math

import torch

from .compiled_power import (
    DENOMINATOR_EPS,
    FIRST_STEP,
    MOMENT_DECAY,
    SECOND_DECAY,
    STEP_DECAY,
    compiled_server_power_control,
)
from .physics import nats, scaled_bits, transmission_delay
from .segment import segment_argmax, segment_max, segment_sum
from .types import LOCAL, Batch

# Received SNRs below this carry no useful rate; the floor keeps logs and steps finite.
_LOG_FLOOR = math.log(1e-30)


def one_hot(batch: Batch, choice: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``choice`` [U] → (``offload`` [E], ``local_offload`` [U]): 1 on each user's chosen
    link, resp. 1 for the users whose choice is LOCAL, 0 elsewhere (``batch.gain``'s dtype)."""
    linked = choice != LOCAL
    offload = torch.zeros_like(batch.gain)
    offload[choice[linked]] = 1.0
    return offload, (~linked).to(batch.gain.dtype)


def group_largest(values: torch.Tensor, group: torch.Tensor, size: int) -> torch.Tensor:
    """[K] → [K] bool: marks each group's largest value (the lowest index on ties)."""
    top = segment_argmax(values, group, size)
    largest = torch.zeros_like(values, dtype=torch.bool)
    largest[top[top >= 0]] = True
    return largest


def exclusive_sum(values: torch.Tensor, group: torch.Tensor, size: int) -> torch.Tensor:
    """[K] → [K]: for each element, the sum of the *other* non-negative ``values`` of its group.

    ``total - own`` would lose up to 1e-16 of the total, which matters when the others are
    near the noise and the element is loud (a lone member at SNR 1e9 would see interference
    1e-7 times the noise instead of 0). Splitting off each group's largest element avoids it:
    the largest sees the plain sum of the rest; any other element k sees
    top + (rest - v_k), whose rounding error, a few ulps of ``rest`` <= (K - 1) top, is a few
    ulps of the result.
    """
    is_top = group_largest(values, group, size)
    top = segment_sum(torch.where(is_top, values, 0.0), group, size)[group]
    rest = segment_sum(torch.where(is_top, 0.0, values), group, size)[group]
    return torch.where(is_top, rest, top + (rest - values).clamp(min=0.0))


def member_links(choice: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(``users`` [K], ``links`` [K]): the users that send their task on a link, and that link."""
    users = torch.nonzero(choice != LOCAL).reshape(-1)
    return users, choice[users]


def transmission_delays(batch: Batch, links: torch.Tensor, power: torch.Tensor) -> torch.Tensor:
    """[K] transmission delay d / (b log2(1 + SINR)) of each member sending on ``links`` [K]
    at ``power`` [K], under the interference of the other members on the same server
    (idle links silent); +inf where the rate is 0."""
    received = power * batch.gain[links]
    servers = batch.link_server[links]
    scenario = batch.link_scenario[links]
    others = exclusive_sum(received, servers, batch.num_servers)
    sinr = received / (others + batch.noise_power[scenario])
    return transmission_delay(batch.task_size[batch.link_user[links]], batch.bandwidth[scenario], sinr)


def fill_server_power(batch: Batch, choice: torch.Tensor, power: torch.Tensor) -> torch.Tensor:
    """[E] the carrying links' ``power`` [E] scaled, server by server, by one common factor
    so that the server's strongest sender is at p_max; links that carry nothing get 0.

    Never worse for feasible powers (<= p_max): the factor a is >= 1, and a member's SINR
    a q_k / (a sum_{l != k} q_l + sigma2) = q_k / (sum_{l != k} q_l + sigma2 / a) rises with a,
    while no other server's band is touched and the CPU split does not depend on power. A
    lone member therefore always ends at full power. A server whose members all have power 0
    (infinite delay) gets p_max on every member, the limit of equal tiny powers scaled up.
    """
    offload, _ = one_hot(batch, choice)
    carries = offload > 0
    carried = torch.where(carries, power, 0.0)
    peak = segment_max(carried, batch.link_server, batch.num_servers, empty=0.0)[batch.link_server]
    # Ratio first, so a peak near the smallest float cannot overflow the factor.
    ratio = torch.where(peak > 0, carried / torch.where(peak > 0, peak, 1.0), 1.0)
    return torch.where(carries, ratio * batch.per_link(batch.p_max), 0.0)


def server_power_control(
    task_size: torch.Tensor,
    snr: torch.Tensor,
    group: torch.Tensor,
    num_groups: int,
    bandwidth: torch.Tensor | float = 1.0,
    steps: int = 30,
    initial: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Power control of ``num_groups`` independent groups of members, each sharing one band.

    Members are flat: ``task_size`` [K], ``snr`` [K] (the SNR of the member's link at full
    power, h p_max / sigma2) and ``group`` [K] (int64 in [0, C)); ``bandwidth`` is [C] or a
    float. Returns each member's power as a fraction of p_max [K] and each group's
    transmission delay [C], sum_k d_k / (b log2(1 + SINR_k)) at those powers (0 for a group
    without members).

    Received powers are optimised in log space with Adam-style normalised steps on the
    analytic gradient, from several starts at once: every member received at the group's
    weakest member's full-power level (good when interference dominates, as with the
    paper's gains), full power (good when noise dominates), and ``initial`` [K] (fractions
    of p_max) when given. The best iterate of any start is kept, so the answer is never
    worse than any start; the step schedule does not depend on ``steps``, so more steps
    never give a worse answer. Each step is a few segment sums over the starts x K members,
    so the cost is O(starts x K x steps).
    """
    weakest = -segment_max(-snr, group, num_groups)
    starts = [weakest[group], snr]
    if initial is not None:
        starts.append(torch.nan_to_num(initial, nan=0.0).clamp(min=0.0, max=1.0) * snr)
    count = len(starts)
    slots = count * num_groups
    slot_group = torch.cat([group + start * num_groups for start in range(count)])
    log_cap = snr.clamp(min=1e-300).log().repeat(count)
    log_received = torch.minimum(torch.cat(starts).clamp(min=1e-300).log().clamp(min=_LOG_FLOOR), log_cap)
    band = torch.as_tensor(bandwidth, dtype=snr.dtype).expand(num_groups)[group]
    bits = scaled_bits(task_size, band).repeat(count)
    best_delay = torch.full((slots,), math.inf, dtype=snr.dtype)
    best_log = log_received
    moment = torch.zeros_like(log_received)
    second = torch.zeros_like(log_received)
    step_size = FIRST_STEP
    for step in range(steps + 1):
        delay, gradient = _group_delay_and_gradient(bits, log_received.exp(), slot_group, slots)
        improved = delay < best_delay
        best_delay = torch.where(improved, delay, best_delay)
        best_log = torch.where(improved[slot_group], log_received, best_log)
        if step == steps:
            break
        moment.mul_(MOMENT_DECAY).add_(gradient, alpha=1 - MOMENT_DECAY)
        second.mul_(SECOND_DECAY).addcmul_(gradient, gradient, value=1 - SECOND_DECAY)
        scale = step_size / (1 - MOMENT_DECAY ** (step + 1))
        denominator = (second / (1 - SECOND_DECAY ** (step + 1))).sqrt_().add_(DENOMINATOR_EPS)
        log_received = torch.minimum((log_received - scale * moment / denominator).clamp_(min=_LOG_FLOOR), log_cap)
        step_size *= STEP_DECAY
    delay, best_start = best_delay.reshape(count, num_groups).min(0)
    # Fractions from log differences, so a member held at its cap gets exactly p_max.
    best_log = (best_log - log_cap).reshape(count, -1)
    fraction = best_log.gather(0, best_start[group].unsqueeze(0))[0].exp().clamp(max=1.0)
    return fraction, delay


def _group_delay_and_gradient(
    bits: torch.Tensor, received: torch.Tensor, group: torch.Tensor, size: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """[size] transmission delay of groups whose members have received SNRs ``received`` [K],
    and its gradient [K] with respect to log ``received``; ``bits`` [K] = d ln2 / b
    (:func:`.physics.scaled_bits`).

    With I = 1 + sum_k q_k (noise 1), member k's rate in nats is L_k = log1p(q_k / (I - q_k));
    the derivative of sum_i d_i ln2 / (b L_i) in q_k is A - w_k / (I - q_k), where
    w_i = d_i ln2 / (b L_i^2) and A = sum_i w_i q_i / (I (I - q_i)).
    """
    total = segment_sum(received, group, size)
    others = exclusive_sum(received, group, size) + 1.0
    member_nats = nats(received / others)
    per_member = bits / member_nats  # physics.scaled_delay, its nats kept for the gradient
    weight = per_member / member_nats
    shared = segment_sum(weight * received / others, group, size) / (1.0 + total)
    gradient = received * (shared[group] - weight / others)
    return segment_sum(per_member, group, size), gradient.nan_to_num_(nan=0.0, posinf=0.0, neginf=0.0)


def grouped_power(batch: Batch, choice: torch.Tensor, initial_power: torch.Tensor, steps: int) -> torch.Tensor:
    """[E] powers after per-server power control of the association ``choice`` [U].

    Each server's members (local users excluded) form one group of
    :func:`server_power_control`, started from ``initial_power`` [E] (watts, <= p_max) among
    its other starts. The control keeps its best iterate; a final exact comparison per
    server then keeps ``initial_power`` wherever the control did not beat it, so no server's
    transmission delay ends worse than at ``initial_power`` even by rounding. Links that
    carry nothing get 0. O(E + K x steps).
    """
    users, links = member_links(choice)
    servers = batch.link_server[links]
    scenario = batch.link_scenario[links]
    p_max = batch.p_max[scenario]
    snr = batch.gain[links] * p_max / batch.noise_power[scenario]
    start = initial_power[links] / p_max
    fraction, _ = compiled_server_power_control(
        batch.task_size[users],
        snr,
        servers,
        batch.num_servers,
        batch.per_server(batch.bandwidth),
        steps,
        start,
        _LOG_FLOOR,
    )
    tuned = fraction * p_max
    tuned_delay = segment_sum(transmission_delays(batch, links, tuned), servers, batch.num_servers)
    start_delay = segment_sum(transmission_delays(batch, links, initial_power[links]), servers, batch.num_servers)
    keep_start = ~(tuned_delay < start_delay)
    power = torch.zeros_like(batch.gain)
    power[links] = torch.where(keep_start[servers], initial_power[links], tuned)
    return power
