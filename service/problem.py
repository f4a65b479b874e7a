"""The MEC delay problem of SPEC section 1, as pure functions over padded dense tensors.

Everything that decides how good an allocation is lives here and nowhere else: the rate,
the per-user delay, the KKT CPU split, the feasibility check, the repair into a feasible
allocation, the per-server power control and the unit normalisation. Training, the
baselines, the benchmarks and the HTTP API all call these functions, so a predicted delay
is the delay.

Shapes use ``B`` scenarios padded to ``N`` users and ``M`` servers. A link is present
where its gain is positive and both ends are real (not padding); absent links carry
exactly zero offload, power and CPU everywhere.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Iterable, Sequence

import torch

LN2 = math.log(2.0)

# The paper's canonical noise power: normalised gains are expressed relative to it, so a
# scenario in real units lands in the same SNR range as the paper's U(0,1) gains.
CANONICAL_NOISE = 1e-9


@dataclass(frozen=True)
class Params:
    """Physical constants of one cell, with the paper's defaults."""

    bandwidth: float = 1.0
    noise_power: float = 1e-9
    cycles_per_bit: float = 1.0
    p_max: float = 1.0

    def __post_init__(self) -> None:
        for name in ("bandwidth", "noise_power", "cycles_per_bit", "p_max"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"params.{name} must be finite and > 0, got {value}")


@dataclass(frozen=True)
class Scenario:
    """One cell: ``task_size`` [N], ``cpu`` [M], ``gain`` [N, M] (0 = no link)."""

    task_size: torch.Tensor
    cpu: torch.Tensor
    gain: torch.Tensor
    params: Params = field(default_factory=Params)

    @property
    def num_users(self) -> int:
        return int(self.task_size.shape[0])

    @property
    def num_servers(self) -> int:
        return int(self.cpu.shape[0])

    @classmethod
    def from_dense(cls, task_size: Sequence[float], cpu: Sequence[float],
                   gain: Sequence[Sequence[float]], params: Params | None = None) -> "Scenario":
        """Build from an N×M gain matrix, rows in user order, columns in server order."""
        task = torch.as_tensor(task_size, dtype=torch.float64).reshape(-1)
        capacity = torch.as_tensor(cpu, dtype=torch.float64).reshape(-1)
        gains = torch.as_tensor(gain, dtype=torch.float64).reshape(task.shape[0], capacity.shape[0])
        return cls(task, capacity, gains.clamp(min=0.0), params or Params())

    @classmethod
    def from_links(cls, task_size: Sequence[float], cpu: Sequence[float],
                   links: Iterable[tuple[int, int, float]], params: Params | None = None) -> "Scenario":
        """Build from ``(user index, server index, gain)`` triples; unlisted pairs have no link."""
        task = torch.as_tensor(task_size, dtype=torch.float64).reshape(-1)
        capacity = torch.as_tensor(cpu, dtype=torch.float64).reshape(-1)
        gains = torch.zeros(task.shape[0], capacity.shape[0], dtype=torch.float64)
        for user, server, value in links:
            gains[user, server] = max(float(value), 0.0)
        return cls(task, capacity, gains, params or Params())

    def links(self) -> list[tuple[int, int, float]]:
        """The present links as ``(user, server, gain)`` triples."""
        users, servers = torch.nonzero(self.gain > 0, as_tuple=True)
        return [(int(i), int(j), float(self.gain[i, j])) for i, j in zip(users, servers)]

    def as_batch(self) -> "Batch":
        return collate([self])


@dataclass(frozen=True)
class Batch:
    """Padded scenarios: ``task_size`` [B, N], ``cpu`` [B, M], ``gain`` [B, N, M].

    Parameters are per scenario, each a [B] tensor. Padded users and servers have zero
    task size, CPU and gain, and are excluded by ``user_mask`` [B, N] and ``server_mask`` [B, M].
    """

    task_size: torch.Tensor
    cpu: torch.Tensor
    gain: torch.Tensor
    user_mask: torch.Tensor
    server_mask: torch.Tensor
    bandwidth: torch.Tensor
    noise_power: torch.Tensor
    cycles_per_bit: torch.Tensor
    p_max: torch.Tensor

    @property
    def link_mask(self) -> torch.Tensor:
        """[B, N, M] bool: the links that exist."""
        return (self.gain > 0) & self.user_mask.unsqueeze(-1) & self.server_mask.unsqueeze(-2)

    @property
    def size(self) -> int:
        return int(self.task_size.shape[0])

    def to(self, dtype: torch.dtype | None = None, device: torch.device | str | None = None) -> "Batch":
        def move(tensor: torch.Tensor) -> torch.Tensor:
            if tensor.dtype == torch.bool:
                return tensor.to(device=device)
            return tensor.to(device=device, dtype=dtype)
        return Batch(*(move(getattr(self, name)) for name in _BATCH_FIELDS))

    def scenario(self, index: int) -> Scenario:
        """Unpad scenario ``index`` back into a :class:`Scenario`."""
        users = self.user_mask[index]
        servers = self.server_mask[index]
        params = Params(float(self.bandwidth[index]), float(self.noise_power[index]),
                        float(self.cycles_per_bit[index]), float(self.p_max[index]))
        return Scenario(self.task_size[index][users], self.cpu[index][servers],
                        self.gain[index][users][:, servers], params)


_BATCH_FIELDS = ("task_size", "cpu", "gain", "user_mask", "server_mask",
                 "bandwidth", "noise_power", "cycles_per_bit", "p_max")


def collate(scenarios: Sequence[Scenario], dtype: torch.dtype = torch.float64) -> Batch:
    """Pad scenarios of different sizes into one :class:`Batch`."""
    if not scenarios:
        raise ValueError("cannot collate an empty list of scenarios")
    size = len(scenarios)
    users = max(s.num_users for s in scenarios)
    servers = max(s.num_servers for s in scenarios)
    task = torch.zeros(size, users, dtype=dtype)
    cpu = torch.zeros(size, servers, dtype=dtype)
    gain = torch.zeros(size, users, servers, dtype=dtype)
    user_mask = torch.zeros(size, users, dtype=torch.bool)
    server_mask = torch.zeros(size, servers, dtype=torch.bool)
    for b, s in enumerate(scenarios):
        n, m = s.num_users, s.num_servers
        task[b, :n] = s.task_size
        cpu[b, :m] = s.cpu
        gain[b, :n, :m] = s.gain
        user_mask[b, :n] = True
        server_mask[b, :m] = True

    def param(name: str) -> torch.Tensor:
        return torch.tensor([getattr(s.params, name) for s in scenarios], dtype=dtype)

    return Batch(task, cpu, gain, user_mask, server_mask, param("bandwidth"),
                 param("noise_power"), param("cycles_per_bit"), param("p_max"))


@dataclass(frozen=True)
class Allocation:
    """Per-link decisions, each shaped like the gain tensor ([N, M] or [B, N, M]).

    ``offload`` is the proportion x_ij, ``power`` the transmit power p_ij and ``cpu_share``
    the absolute CPU f_ij that server j gives user i's subtask.
    """

    offload: torch.Tensor
    power: torch.Tensor
    cpu_share: torch.Tensor

    def scenario(self, batch: Batch, index: int) -> "Allocation":
        """Unpad allocation ``index`` of a batched allocation."""
        users = batch.user_mask[index]
        servers = batch.server_mask[index]
        return Allocation(*(t[index][users][:, servers] for t in (self.offload, self.power, self.cpu_share)))

    def batched(self) -> "Allocation":
        """Add a leading batch dimension to a single-scenario allocation."""
        return Allocation(self.offload.unsqueeze(0), self.power.unsqueeze(0), self.cpu_share.unsqueeze(0))


@dataclass(frozen=True)
class UserDelays:
    """Per-user delay parts, [B, N]; padded users are 0."""

    transmission: torch.Tensor
    computing: torch.Tensor
    user_mask: torch.Tensor

    @property
    def total_per_user(self) -> torch.Tensor:
        return self.transmission + self.computing

    def mean(self) -> torch.Tensor:
        """[B] mean over real users of D_i: the number the paper's tables report."""
        return self.total().div(self.user_mask.sum(-1).clamp(min=1))

    def total(self) -> torch.Tensor:
        """[B] sum over users of D_i."""
        return self.total_per_user.masked_fill(~self.user_mask, 0.0).sum(-1)

    def max(self) -> torch.Tensor:
        """[B] worst user's delay."""
        return self.total_per_user.masked_fill(~self.user_mask, -math.inf).amax(-1)


def _column(values: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """Broadcast a [B] parameter against a [B, N, M] or [B, N] tensor."""
    return values.reshape(values.shape + (1,) * (like.dim() - 1))


def transmission_rates(batch: Batch, power: torch.Tensor) -> torch.Tensor:
    """[B, N, M] Shannon rate of every link under the interference of its server's band."""
    received = power * batch.gain * batch.link_mask
    # Total minus own loses about 1e-16 of the total in float64, far below the noise power;
    # in float32 it would not be, which is why the objective is always evaluated in float64.
    others = received.sum(dim=-2, keepdim=True) - received
    others = others.clamp(min=0.0)
    sinr = received / (others + _column(batch.noise_power, received))
    return _column(batch.bandwidth, received) * torch.log1p(sinr) / LN2


def link_delays(batch: Batch, allocation: Allocation, rate_floor: float = 0.0,
                cpu_floor: float = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
    """[B, N, M] transmission and computing delay of every link, SPEC section 1 semantics.

    A link with zero offload contributes exactly 0. A link with positive offload and zero
    rate or CPU is infinite, unless a positive ``rate_floor`` / ``cpu_floor`` is given:
    training passes small floors so the loss stays finite and its gradient keeps pushing
    offload away from such links.
    """
    offload = allocation.offload * batch.link_mask
    carries = offload > 0
    rate = transmission_rates(batch, allocation.power)
    cpu = allocation.cpu_share
    if rate_floor > 0:
        rate = rate.clamp(min=rate_floor)
    if cpu_floor > 0:
        cpu = cpu.clamp(min=cpu_floor)
    # Safe denominators keep the unselected branch finite, so gradients through
    # torch.where never see 0 * inf.
    rate = torch.where(carries, rate, torch.ones_like(rate))
    cpu = torch.where(carries, cpu, torch.ones_like(cpu))
    bits = batch.task_size.unsqueeze(-1) * offload
    zero = torch.zeros_like(bits)
    transmission = torch.where(carries, bits / rate, zero)
    computing = torch.where(carries, _column(batch.cycles_per_bit, bits) * bits / cpu, zero)
    return transmission, computing


def user_delays(batch: Batch, allocation: Allocation, rate_floor: float = 0.0,
                cpu_floor: float = 0.0) -> UserDelays:
    """Per-user transmission and computing delay; see :func:`link_delays` for the semantics."""
    transmission, computing = link_delays(batch, allocation, rate_floor, cpu_floor)
    return UserDelays(transmission.sum(-1), computing.sum(-1), batch.user_mask)


def kkt_cpu_split(batch: Batch, offload: torch.Tensor, eps: float = 0.0) -> torch.Tensor:
    """[B, N, M] the CPU split minimising computing delay for a fixed offload.

    f_ij = f_j sqrt(d_i x_ij) / sum_k sqrt(d_k x_kj). A positive ``eps`` inside the square
    root keeps its gradient finite at x = 0 during training; it is 0 for exact answers.
    """
    weight = torch.sqrt(batch.task_size.unsqueeze(-1) * offload * batch.link_mask + eps)
    weight = weight * batch.link_mask
    load = weight.sum(dim=-2, keepdim=True)
    share = weight / torch.where(load > 0, load, torch.ones_like(load))
    return share * batch.cpu.unsqueeze(-2)


def server_computing_delay(batch: Batch, offload: torch.Tensor) -> torch.Tensor:
    """[B, M] server j's total computing delay under the KKT split: c (sum_i sqrt(d_i x_ij))^2 / f_j."""
    root = torch.sqrt(batch.task_size.unsqueeze(-1) * offload * batch.link_mask).sum(-2)
    cpu = torch.where(batch.server_mask, batch.cpu, torch.ones_like(batch.cpu))
    return _column(batch.cycles_per_bit, root) * root.square() / cpu


def computing_lower_bound(batch: Batch) -> torch.Tensor:
    """[B] mean delay >= c (sum_i sqrt d_i)^2 / (N sum_j f_j), SPEC section 1."""
    roots = torch.sqrt(batch.task_size * batch.user_mask).sum(-1)
    users = batch.user_mask.sum(-1).clamp(min=1)
    return batch.cycles_per_bit * roots.square() / (users * (batch.cpu * batch.server_mask).sum(-1))


def feasibility_violations(scenario: Scenario, allocation: Allocation, tol: float = 1e-9) -> list[str]:
    """Every constraint of SPEC section 1 that ``allocation`` breaks, as readable messages.

    An empty list means the allocation is feasible and its delay is finite.
    """
    problems: list[str] = []
    present = scenario.gain > 0
    tensors = {"offload": allocation.offload, "power": allocation.power, "cpu": allocation.cpu_share}
    for name, tensor in tensors.items():
        if tuple(tensor.shape) != tuple(scenario.gain.shape):
            return [f"{name} has shape {tuple(tensor.shape)}, expected {tuple(scenario.gain.shape)}"]
        if not torch.isfinite(tensor).all():
            problems.append(f"{name} has non-finite values")
        if (tensor < 0).any():
            problems.append(f"{name} has negative values")
        if (tensor[~present] != 0).any():
            problems.append(f"{name} is nonzero on absent links")
    offload_sum = allocation.offload.sum(-1)
    for i in torch.nonzero((offload_sum - 1).abs() > tol).flatten().tolist():
        problems.append(f"user {i} offload sums to {float(offload_sum[i])!r}, expected 1")
    power_sum = allocation.power.sum(-1)
    for i in torch.nonzero(power_sum > scenario.params.p_max * (1 + tol)).flatten().tolist():
        problems.append(f"user {i} power sums to {float(power_sum[i])!r} > p_max {scenario.params.p_max}")
    cpu_sum = allocation.cpu_share.sum(0)
    for j in torch.nonzero(cpu_sum > scenario.cpu * (1 + tol)).flatten().tolist():
        problems.append(f"server {j} cpu sums to {float(cpu_sum[j])!r} > capacity {float(scenario.cpu[j])}")
    delays = user_delays(scenario.as_batch(), allocation.batched())
    for i in torch.nonzero(~torch.isfinite(delays.total_per_user[0])).flatten().tolist():
        problems.append(f"user {i} has infinite delay (offload on a link with zero rate or cpu)")
    return problems


@dataclass(frozen=True)
class DelayReport:
    """The float64 delay of one allocation: per-user parts and the three summaries."""

    transmission: torch.Tensor
    computing: torch.Tensor

    @property
    def per_user(self) -> torch.Tensor:
        return self.transmission + self.computing

    @property
    def mean(self) -> float:
        return float(self.per_user.mean())

    @property
    def total(self) -> float:
        return float(self.per_user.sum())

    @property
    def max(self) -> float:
        return float(self.per_user.max())

    @property
    def finite(self) -> bool:
        return bool(torch.isfinite(self.per_user).all())


def evaluate(scenario: Scenario, allocation: Allocation) -> DelayReport:
    """Exact float64 delay of one allocation of one scenario (infinite delays are kept)."""
    batch = scenario.as_batch()
    exact = Allocation(*(t.to(torch.float64) for t in (allocation.offload, allocation.power,
                                                       allocation.cpu_share))).batched()
    delays = user_delays(batch, exact)
    return DelayReport(delays.transmission[0], delays.computing[0])


def batch_mean_delay(batch: Batch, allocation: Allocation) -> torch.Tensor:
    """[B] exact mean delay per scenario of a batched allocation."""
    return user_delays(batch, allocation).mean()


def best_link(batch: Batch) -> torch.Tensor:
    """[B, N] index of every user's strongest link."""
    return batch.gain.masked_fill(~batch.link_mask, -1.0).argmax(-1)


def one_hot_association(batch: Batch, server: torch.Tensor) -> torch.Tensor:
    """[B, N, M] offload 1 on the chosen server of each real user, 0 elsewhere."""
    offload = torch.zeros_like(batch.gain)
    offload.scatter_(-1, server.unsqueeze(-1), 1.0)
    return offload * batch.link_mask


def make_feasible(batch: Batch, offload: torch.Tensor, power: torch.Tensor,
                  cpu_share: torch.Tensor | None = None) -> Allocation:
    """Turn any non-negative output into an exactly feasible allocation with finite delay.

    - offload: negatives, non-finite values and absent links are zeroed, links whose rate
      is 0 (no power, or a power that underflows) are dropped (they could never finish),
      and each user's row is renormalised;
      a user left with nothing goes whole to its strongest link, at full power;
    - power: zero wherever nothing is offloaded (it would only interfere), scaled down to p_max;
    - cpu: the KKT split when ``cpu_share`` is None, otherwise the given shares on carrying
      links, scaled down to each server's capacity, with carrying links that got no CPU
      filled in by the KKT split.
    """
    present = batch.link_mask
    offload = torch.nan_to_num(offload, nan=0.0, posinf=0.0).clamp(min=0.0) * present
    power = torch.nan_to_num(power, nan=0.0, posinf=0.0).clamp(min=0.0) * present
    # A power so small that d / rate overflows (e.g. 1e-320 * h) cannot carry data either;
    # dropping such links only removes interference, so the other rates do not fall.
    offload = offload * _can_finish(batch.task_size.unsqueeze(-1), transmission_rates(batch, power))
    row = offload.sum(-1, keepdim=True)
    fallback = one_hot_association(batch, best_link(batch))
    stranded = (row <= 0) & batch.user_mask.unsqueeze(-1)
    offload = torch.where(stranded, fallback, offload / torch.where(row > 0, row, torch.ones_like(row)))
    p_max = _column(batch.p_max, power)
    power = torch.where(stranded, fallback * p_max, power) * (offload > 0)
    power_sum = power.sum(-1, keepdim=True)
    power = power * torch.where(power_sum > p_max, p_max / power_sum.clamp(min=1e-300), torch.ones_like(power_sum))
    return Allocation(offload, power, _feasible_cpu(batch, offload, cpu_share))


def _can_finish(work: torch.Tensor, speed: torch.Tensor) -> torch.Tensor:
    """Where ``work / speed`` is a finite time (speed > 0 and no overflow)."""
    return (speed > 0) & torch.isfinite(work / torch.where(speed > 0, speed, torch.ones_like(speed)))


def _feasible_cpu(batch: Batch, offload: torch.Tensor, cpu_share: torch.Tensor | None) -> torch.Tensor:
    kkt = kkt_cpu_split(batch, offload)
    if cpu_share is None:
        return kkt
    carries = offload > 0
    cpu = torch.nan_to_num(cpu_share, nan=0.0, posinf=0.0).clamp(min=0.0) * carries
    starved = carries & ~_can_finish(_column(batch.cycles_per_bit, offload) * batch.task_size.unsqueeze(-1), cpu)
    if starved.any():
        # Give starved links the KKT share and shrink the rest to make room.
        cpu = torch.where(starved, kkt, cpu)
    used = cpu.sum(-2, keepdim=True)
    capacity = batch.cpu.unsqueeze(-2)
    scale = torch.where(used > capacity, capacity / used.clamp(min=1e-300), torch.ones_like(used))
    return cpu * scale


def fill_server_power(batch: Batch, offload: torch.Tensor, power: torch.Tensor) -> torch.Tensor:
    """[B, N, M] powers scaled up, server by server, until the strongest sender is at p_max.

    For an allocation where every user carries data on one link only. Scaling every power
    on one server's band by the same factor above 1 raises every SINR there, since
    q_i / (sum_k q_k + noise) grows with the factor, and it touches no other server, so the
    result is never worse. A lone user on a server always ends at full power.
    """
    carried = power * ((offload > 0) & batch.link_mask)
    peak = carried.amax(dim=-2, keepdim=True)
    p_max = _column(batch.p_max, carried)
    factor = torch.where(peak > 0, p_max / peak.clamp(min=1e-300), torch.ones_like(peak))
    return (carried * factor.clamp(min=1.0)).minimum(p_max)


# Received SNRs below this carry no useful rate; the floor keeps logs and steps finite.
_LOG_FLOOR = math.log(1e-30)


def server_power_control(task_size: torch.Tensor, snr: torch.Tensor, members: torch.Tensor,
                         bandwidth: float = 1.0, steps: int = 30,
                         initial: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Power control for ``C`` independent groups of users, each sharing one server's band.

    ``task_size`` [C, K] and ``snr`` [C, K] describe each group's members: task size and the
    SNR of the member's link at full power, h p_max / sigma2; ``members`` [C, K] bool marks
    real members (padding slots are ignored). Returns the power of every member as a
    fraction of p_max [C, K] (0 on padding) and each group's total transmission delay [C],
    sum_k d_k / (b log2(1 + SINR_k)), which is what :func:`link_delays` gives for those powers.

    Received powers are optimised in log space with Adam-style normalised steps on an
    analytic gradient, from two starts at once -- every member received at the weakest
    member's full-power level (a good start when interference dominates, as with the
    paper's gains), and full power (good when noise dominates) -- plus ``initial`` [C, K]
    (fractions of p_max) when given. The best iterate of any start is returned, so the
    answer is never worse than any start; the step schedule does not depend on ``steps``,
    so more steps never give a worse answer.
    """
    snr = snr * members
    level = snr.masked_fill(~members, math.inf).amin(-1, keepdim=True).expand_as(snr)
    starts = [level, snr] + ([initial.clamp(max=1.0) * snr] if initial is not None else [])
    count = len(starts)
    mask = members.repeat(count, 1)
    log_cap = snr.repeat(count, 1).clamp(min=1e-300).log()
    log_received = torch.minimum(torch.cat(starts).clamp(min=1e-300).log().clamp(min=_LOG_FLOOR), log_cap)
    received = log_received.exp() * mask
    scaled_bits = (task_size * members).repeat(count, 1) * (LN2 / bandwidth)
    padding = (~mask).to(received.dtype)
    best_delay = torch.full((received.shape[0],), math.inf, dtype=received.dtype)
    best_log = log_received
    moment = torch.zeros_like(received)
    second = torch.zeros_like(received)
    step_size = 0.5
    for step in range(steps + 1):
        delay, gradient = _group_delay_and_gradient(scaled_bits, received, padding)
        improved = delay < best_delay
        best_delay = torch.where(improved, delay, best_delay)
        best_log = torch.where(improved.unsqueeze(-1), log_received, best_log)
        if step == steps:
            break
        moment.mul_(0.8).add_(gradient, alpha=0.2)
        second.mul_(0.95).addcmul_(gradient, gradient, value=0.05)
        scale = step_size / (1 - 0.8 ** (step + 1))
        denominator = (second / (1 - 0.95 ** (step + 1))).sqrt_().add_(1e-12)
        log_received = torch.minimum((log_received - scale * moment / denominator).clamp_(min=_LOG_FLOOR), log_cap)
        received = log_received.exp() * mask
        step_size *= 0.93
    delay, choice = best_delay.reshape(count, -1).min(0)
    # Fractions from log differences, so a member held at its cap gets exactly p_max.
    best_log = (best_log - log_cap).reshape(count, *snr.shape)
    best_log = best_log.gather(0, choice.reshape(1, -1, 1).expand(1, *snr.shape))[0]
    fraction = torch.where(members, best_log.exp(), torch.zeros_like(best_log)).clamp(max=1.0)
    return fraction, delay


def _group_delay_and_gradient(scaled_bits: torch.Tensor, received: torch.Tensor,
                              padding: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """[C] transmission delay of groups with received SNRs ``received`` [C, K], and its
    gradient [C, K] with respect to log ``received``; ``scaled_bits`` = d ln2 / b (0 on
    padding), ``padding`` = 1.0 on padding slots.

    With I = 1 + sum_k q_k, member k's rate in nats is L_k = log1p(q_k / (I - q_k)); the
    derivative of sum_i d_i ln2 / (b L_i) in q_k is A - w_k / (I - q_k), where
    w_i = d_i ln2 / (b L_i^2) and A = sum_i w_i q_i / (I (I - q_i)).
    """
    total = received.sum(-1, keepdim=True)
    others = (total - received).clamp_(min=0.0).add_(1.0)
    nats = torch.log1p(received / others).add_(padding)
    per_member = scaled_bits / nats
    weight = per_member / nats
    shared = (weight * received / others).sum(-1, keepdim=True) / (1.0 + total)
    gradient = received * (shared - weight / others)
    return per_member.sum(-1), gradient.nan_to_num_(nan=0.0, posinf=0.0, neginf=0.0)


@dataclass(frozen=True)
class Scale:
    """How a scenario was mapped to canonical units, so allocations map back exactly.

    Canonical units: bandwidth 1, cycles per bit 1, p_max 1, noise 1e-9, task sizes
    divided by ``task_unit`` (twice their mean), CPU divided by c·b. The objective in
    canonical units is the true one times ``b / task_unit``, so the argmin is unchanged.
    """

    task_unit: torch.Tensor
    cpu_unit: torch.Tensor
    p_max: torch.Tensor
    delay_unit: torch.Tensor


def normalise(batch: Batch) -> tuple[Batch, Scale]:
    """Map a batch to canonical units (see :class:`Scale`); the optimal proportions are unchanged."""
    users = batch.user_mask.sum(-1).clamp(min=1)
    task_unit = 2.0 * (batch.task_size * batch.user_mask).sum(-1) / users
    task_unit = torch.where(task_unit > 0, task_unit, torch.ones_like(task_unit))
    cpu_unit = batch.cycles_per_bit * batch.bandwidth
    gain_unit = batch.p_max * CANONICAL_NOISE / batch.noise_power
    ones = torch.ones_like(batch.bandwidth)
    canonical = replace(
        batch,
        task_size=batch.task_size / task_unit.unsqueeze(-1),
        cpu=batch.cpu / cpu_unit.unsqueeze(-1),
        gain=batch.gain * _column(gain_unit, batch.gain),
        bandwidth=ones, noise_power=ones * CANONICAL_NOISE, cycles_per_bit=ones, p_max=ones,
    )
    return canonical, Scale(task_unit, cpu_unit, batch.p_max, task_unit / batch.bandwidth)


def denormalise(allocation: Allocation, scale: Scale) -> Allocation:
    """Map a canonical-unit allocation back to the scenario's own units."""
    power = allocation.power * _column(scale.p_max, allocation.power)
    cpu = allocation.cpu_share * _column(scale.cpu_unit, allocation.cpu_share)
    return Allocation(allocation.offload, power, cpu)


def relaxed_user_delays(batch: Batch, offload: torch.Tensor, power: torch.Tensor,
                        rate_floor: float = 1e-9, sqrt_eps: float = 1e-12) -> UserDelays:
    """A smooth relaxation of the objective for training, exact at one-hot offloads.

    ``power`` [B, N, M] is each link's power *if it carries data*. A link's power interferes
    at its server in proportion to the offload it carries, i.e. the expected interference
    when each user picks one server with probabilities ``offload``; at a one-hot offload
    that is exactly the true interference with idle links silent. The CPU is split by KKT.

    Numerics: a ``rate_floor`` is *added* to every rate (not clamped, so the gradient still
    pushes power up on a starved link) and ``sqrt_eps`` keeps the KKT square root
    differentiable at x = 0; with both, delays and gradients stay finite in float64 even
    at h -> 0 or power -> 0. Call it with float64 tensors.
    """
    mask = batch.link_mask
    offload = offload * mask
    received = power * batch.gain * mask
    heard = offload * received
    interference = (heard.sum(dim=-2, keepdim=True) - heard).clamp(min=0.0)
    sinr = received / (interference + _column(batch.noise_power, received))
    rate = _column(batch.bandwidth, received) * torch.log1p(sinr) / LN2 + rate_floor
    bits = batch.task_size.unsqueeze(-1) * offload
    carries = bits > 0
    zero = torch.zeros_like(bits)
    # Safe denominators on idle links keep torch.where's unselected branch free of 0/0.
    rate = torch.where(carries, rate, torch.ones_like(rate))
    transmission = torch.where(carries, bits / rate, zero)
    cpu = kkt_cpu_split(batch, offload, eps=sqrt_eps)
    cpu = torch.where(carries, cpu, torch.ones_like(cpu))
    computing = torch.where(carries, _column(batch.cycles_per_bit, bits) * bits / cpu, zero)
    return UserDelays(transmission.sum(-1), computing.sum(-1), batch.user_mask)


def single_move_deltas(batch: Batch, association: torch.Tensor, link_power: torch.Tensor) -> torch.Tensor:
    """[B, N, M] change of the *total* delay if user i alone moved its whole task to server j.

    ``association`` [B, N] is each user's server; ``link_power`` [B, N, M] the power a link
    uses when it carries the task (the other users keep theirs, idle links are silent);
    the CPU is split by KKT before and after. Moves touching disjoint pairs of servers do not
    interact, so their deltas add up exactly. Entries for the current server, absent links
    and padded users are +inf; a move whose new rate is 0 is +inf too.
    """
    mask = batch.link_mask
    users = batch.user_mask
    received = link_power * batch.gain * mask
    chosen = one_hot_association(batch, association)
    own = (received * chosen).sum(-1)
    total = (received * chosen).sum(-2)
    noise = batch.noise_power.unsqueeze(-1)
    scale = (LN2 / batch.bandwidth).unsqueeze(-1)
    task = batch.task_size * users
    home_total = total.gather(-1, association)
    transmission = torch.where(users, task * scale / torch.log1p(own / (home_total - own + noise)), 0.0)
    server_transmission = (chosen * transmission.unsqueeze(-1)).sum(-2)
    roots = torch.sqrt(task)
    load = (chosen * roots.unsqueeze(-1)).sum(-2)
    cycles = batch.cycles_per_bit.unsqueeze(-1)
    cpu = torch.where(batch.server_mask, batch.cpu, torch.ones_like(batch.cpu))
    server_cost = server_transmission + cycles * load.square() / cpu
    # Row i, column k: user k's transmission delay once user i leaves (same server only) ...
    same = (association.unsqueeze(-1) == association.unsqueeze(-2)) & users.unsqueeze(-1) & users.unsqueeze(-2)
    same &= ~torch.eye(association.shape[-1], dtype=torch.bool).unsqueeze(0)
    left = (home_total - own).unsqueeze(-2) - own.unsqueeze(-1)
    after_leave = _delay_or_zero(task.unsqueeze(-2), own.unsqueeze(-2), left.clamp(min=0.0), noise.unsqueeze(-1),
                                 scale.unsqueeze(-1), same)
    home_load = load.gather(-1, association)
    home_cpu = cpu.gather(-1, association)
    leave_cost = after_leave.sum(-1) + cycles * (home_load - roots).clamp(min=0.0).square() / home_cpu
    # ... and once user i joins user k's server, adding its received power there.
    joining = received.gather(-1, association.unsqueeze(-2).expand(-1, association.shape[-1], -1))
    others = (home_total - own).unsqueeze(-2) + joining
    real = users.unsqueeze(-1) & users.unsqueeze(-2)
    after_join = _delay_or_zero(task.unsqueeze(-2), own.unsqueeze(-2), others, noise.unsqueeze(-1),
                                scale.unsqueeze(-1), real)
    join_transmission = after_join @ chosen + _delay_or_zero(task.unsqueeze(-1), received, total.unsqueeze(-2),
                                                             noise.unsqueeze(-1), scale.unsqueeze(-1), mask)
    join_cost = join_transmission + cycles.unsqueeze(-1) * (load.unsqueeze(-2) + roots.unsqueeze(-1)).square() \
        / cpu.unsqueeze(-2)
    home_cost = server_cost.gather(-1, association)
    delta = leave_cost.unsqueeze(-1) + join_cost - home_cost.unsqueeze(-1) - server_cost.unsqueeze(-2)
    allowed = mask & (chosen == 0) & (received > 0)
    return torch.where(allowed, torch.nan_to_num(delta, nan=math.inf), math.inf)


def _delay_or_zero(task: torch.Tensor, received: torch.Tensor, interference: torch.Tensor, noise: torch.Tensor,
                   scale: torch.Tensor, where: torch.Tensor) -> torch.Tensor:
    """d ln2 / (b ln(1 + received / (interference + noise))) where ``where``, else 0 (inf at rate 0)."""
    rate = torch.log1p(received / (interference + noise))
    return torch.where(where, task * scale / rate, 0.0)
