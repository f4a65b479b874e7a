"""Feasibility: the check of the constraints of docs/API.md, and the repair of any network
output into a feasible allocation with finite delay.

Shapes: U users, S servers, E links of a :class:`Batch` (or N users of a
:class:`Scenario`). Everything is linear in links.

A user's **safe option** is one whose delay stays at most :data:`DELAY_LIMIT` whatever the
other users do within the constraints (see :func:`safe_options`). Repairs send users that
cannot be served otherwise to their safe option, so the repaired delay is finite whenever
every user has one; :func:`normalise` in ``units.py`` refuses cells where some user has none.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from ..wording import counted
from .compiled_check import passing_delays
from .objective import DelayReport, evaluate, kkt_cpu_split, others_at_server, transmission_rates, user_delays
from .physics import rate
from .segment import segment_argmax, segment_max, segment_sum
from .types import LOCAL, Allocation, Batch, Scenario

# A delay above this is treated as hopeless. Far below float64's 1.8e308, so the rounding
# slack of a few ulps in sums that bound a safe option's delay can never overflow it.
DELAY_LIMIT = 1e300

# At most this many offenders of one kind are named in a violation list.
_NAMED = 5


def _named(kind: str, indices: list[int], describe: Callable[[int], str]) -> list[str]:
    """Messages for the first offenders of one kind (a singular noun), and a count of the rest."""
    messages = [describe(i) for i in indices[:_NAMED]]
    if len(indices) > _NAMED:
        messages.append(f"... and {counted(len(indices) - _NAMED, 'more ' + kind)}")
    return messages


def _shape_problems(scenario: Scenario, allocation: Allocation) -> list[str]:
    expected = {
        "offload": scenario.num_links,
        "power": scenario.num_links,
        "cpu_share": scenario.num_links,
        "local_offload": scenario.num_users,
    }
    return [
        f"{name} has shape {tuple(getattr(allocation, name).shape)}, expected ({size},)"
        for name, size in expected.items()
        if tuple(getattr(allocation, name).shape) != (size,)
    ]


def feasibility_violations(scenario: Scenario, allocation: Allocation, tol: float = 1e-9) -> list[str]:
    """Every constraint of docs/MODEL.md that ``allocation`` breaks, as readable messages; an
    empty list means feasible with a finite delay (see :func:`checked_report`)."""
    return checked_report(scenario, allocation, tol)[1]


def checked_report(
    scenario: Scenario, allocation: Allocation, tol: float = 1e-9
) -> tuple[DelayReport | None, list[str]]:
    """The exact delay of ``allocation`` and every constraint it breaks, from one evaluation.

    Checked: shapes ([E] per link, [N] local); finite and non-negative values; per user
    |sum_j x_ij + x_i0 - 1| <= tol; sum_j p_ij <= p_max (1 + tol); per server
    sum_i f_ij <= f_j (1 + tol); no local share on a device without a CPU; finite delay.
    The report is None only when the shapes do not match the scenario's. An answer that
    passes is scored by the compiled kernels (:mod:`.compiled_check`, the same bits); any
    other is checked by the tensor code below, which names what it breaks.
    """
    problems = _shape_problems(scenario, allocation)
    if problems:
        return None, problems
    allocation = allocation.to(torch.float64)
    passed = passing_delays(scenario, allocation, tol)
    if passed is not None:  # the compiled check's bits, for an answer that breaks nothing
        return DelayReport(*passed), problems
    return tensor_checked_report(scenario, allocation, tol)


def tensor_checked_report(
    scenario: Scenario, allocation: Allocation, tol: float = 1e-9
) -> tuple[DelayReport, list[str]]:
    """:func:`checked_report` in tensor operations, for a float64 ``allocation`` whose shapes
    fit: the reference the compiled check is tested against, and the check that names what
    an answer breaks."""
    problems: list[str] = []
    for name in ("offload", "power", "cpu_share", "local_offload"):
        tensor = getattr(allocation, name)
        if not bool(torch.isfinite(tensor).all()):
            problems.append(f"{name} has non-finite values")
        if bool((tensor < 0).any()):
            problems.append(f"{name} has negative values")
    users, servers, n = scenario.link_user, scenario.link_server, scenario.num_users
    offload_sum = segment_sum(allocation.offload, users, n) + allocation.local_offload
    bad = torch.nonzero(~((offload_sum - 1).abs() <= tol)).flatten().tolist()
    problems += _named("user", bad, lambda i: f"user {i} offload sums to {float(offload_sum[i])!r}, expected 1")
    no_cpu = torch.nonzero((allocation.local_offload > 0) & (scenario.local_cpu <= 0)).flatten().tolist()
    problems += _named("user", no_cpu, lambda i: f"user {i} has a local share but no local CPU")
    p_max = scenario.params.p_max
    power_sum = segment_sum(allocation.power, users, n)
    bad = torch.nonzero(power_sum > p_max * (1 + tol)).flatten().tolist()
    problems += _named("user", bad, lambda i: f"user {i} power sums to {float(power_sum[i])!r} > p_max {p_max!r}")
    cpu_sum = segment_sum(allocation.cpu_share, servers, scenario.num_servers)
    bad = torch.nonzero(cpu_sum > scenario.cpu * (1 + tol)).flatten().tolist()
    problems += _named(
        "server", bad, lambda j: f"server {j} cpu sums to {float(cpu_sum[j])!r} > capacity {float(scenario.cpu[j])!r}"
    )
    report = evaluate(scenario, allocation)
    delay = report.per_user
    bad = torch.nonzero(~torch.isfinite(delay)).flatten().tolist()
    problems += _named(
        "user",
        bad,
        lambda i: (
            f"user {i} has delay {float(delay[i])!r} (a share on a link "
            "with zero rate or cpu, or on a device without a CPU)"
        ),
    )
    return report, problems


def worst_case_delays(batch: Batch) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """([E], [E], [U]): the transmission and computing delay of a user's whole task on each
    link in the worst case the constraints and :func:`make_feasible` allow, and the local
    delay c d / f_loc of each device (+inf without a CPU; NaN from overflow in raw units).

    The worst case of a link, for the user at p_max: every other link of its server at
    p_max, every user linked to the server sending its whole task there, and half of the
    resulting KKT CPU share (the least the repair ever gives a carrying link).
    """
    p_max = batch.per_link(batch.p_max)
    received = p_max * batch.gain
    sinr = received / (others_at_server(batch, received) + batch.per_link(batch.noise_power))
    link_rate = rate(batch.per_link(batch.bandwidth), sinr)
    task = batch.task_size[batch.link_user]
    half_share = kkt_cpu_split(batch, torch.ones_like(batch.gain)) / 2
    cycles = batch.per_link(batch.cycles_per_bit) * task
    transmission = torch.where(link_rate > 0, task / link_rate, torch.full_like(task, float("inf")))
    computing = torch.where(half_share > 0, cycles / half_share, torch.full_like(task, float("inf")))
    local_cycles = batch.per_user(batch.cycles_per_bit) * batch.task_size
    local = torch.where(batch.has_local, local_cycles / batch.local_cpu, torch.full_like(local_cycles, float("inf")))
    return transmission, computing, local


def safe_options(batch: Batch, limit: float = DELAY_LIMIT) -> tuple[torch.Tensor, torch.Tensor]:
    """(link_safe [E] bool, local_safe [U] bool): the options whose delay stays <= ``limit``
    whatever the other users do, i.e. whose :func:`worst_case_delays` are <= ``limit``
    (NaN counts as unsafe)."""
    transmission, computing, local = worst_case_delays(batch)
    return transmission + computing <= limit, local <= limit


def fallback_choice(batch: Batch) -> torch.Tensor:
    """[U] int64: where a user goes when nothing else works: LOCAL if its local CPU is safe,
    else its strongest safe link, else (only in cells :func:`normalise` refuses) its
    strongest link, or LOCAL for a user without links.

    Away from float64's edges every option is safe, so this is: local when the device has
    a CPU, else the strongest link.
    """
    link_safe, local_safe = safe_options(batch)
    users = batch.num_users
    strongest_safe = segment_argmax(
        torch.where(link_safe, batch.gain, torch.full_like(batch.gain, -1.0)), batch.link_user, users
    )
    has_safe = segment_max(link_safe.to(batch.gain.dtype), batch.link_user, users, empty=0.0) > 0
    strongest = segment_argmax(batch.gain, batch.link_user, users)
    link = torch.where(has_safe, strongest_safe, strongest)
    return torch.where(local_safe, torch.full_like(link, LOCAL), link)


def allocation_from_choice(batch: Batch, choice: torch.Tensor) -> Allocation:
    """The allocation that sends each user's whole task where ``choice`` [U] says (a global
    link index or LOCAL), at p_max on that link, every other link silent, CPU split by KKT."""
    offload, local = _one_hot(batch, choice)
    power = offload * batch.per_link(batch.p_max)
    return Allocation(offload, power, kkt_cpu_split(batch, offload), local)


def _one_hot(batch: Batch, choice: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """([E], [U]) offload 1 on each user's chosen link, local share 1 where it chose LOCAL."""
    offload = torch.zeros_like(batch.gain)
    on_link = choice >= 0
    offload[choice[on_link]] = 1.0
    return offload, (~on_link).to(batch.gain.dtype)


def _clean(values: torch.Tensor) -> torch.Tensor:
    """NaN, infinities, negatives and subnormals (they have lost their precision) to 0, in float64."""
    values = values.detach().to(torch.float64)
    tiny = torch.finfo(torch.float64).tiny
    return torch.where(torch.isfinite(values) & (values >= tiny), values, torch.zeros_like(values))


def _can_finish(work: torch.Tensor, speed: torch.Tensor) -> torch.Tensor:
    """Where ``work / speed`` is a time of at most DELAY_LIMIT (speed > 0, no overflow)."""
    return (speed > 0) & (work / torch.where(speed > 0, speed, torch.ones_like(speed)) <= DELAY_LIMIT)


def _peak(values: torch.Tensor, index: torch.Tensor, size: int, extra: torch.Tensor | None = None) -> torch.Tensor:
    """[size] each segment's largest value (and ``extra`` [size]), 1 where all are 0."""
    peak = segment_max(values, index, size, empty=0.0)
    if extra is not None:
        peak = torch.maximum(peak, extra)
    return torch.where(peak > 0, peak, torch.ones_like(peak))


def _rescale(
    values: torch.Tensor, index: torch.Tensor, size: int, target: torch.Tensor, only_down: bool
) -> torch.Tensor:
    """Scale each segment of non-negative finite ``values`` [E] so it sums to ``target`` [size]
    (only where it sums to more when ``only_down``). Dividing by the segment's peak first
    keeps the sum from overflowing; an all-zero segment stays 0."""
    peak = _peak(values, index, size)
    scaled = values / peak[index]
    total = segment_sum(scaled, index, size)
    over = total * peak > target if only_down else total > 0
    factor = torch.where(over, target / torch.where(total > 0, total, torch.ones_like(total)), torch.ones_like(total))
    return torch.where(over[index], scaled * factor[index], values)


def make_feasible(
    batch: Batch,
    offload: torch.Tensor,
    local_offload: torch.Tensor,
    power: torch.Tensor,
    cpu_share: torch.Tensor | None = None,
) -> Allocation:
    """Turn any output (``offload``, ``power``, ``cpu_share`` [E], ``local_offload`` [U];
    NaN, inf and negatives allowed) into a feasible float64 allocation with finite delay.

    "Cannot finish" below means: the time (work / speed) is over DELAY_LIMIT, or infinite.

    - every input: NaN, infinities, negatives and subnormals become 0.
    - offload: local shares of devices whose CPU cannot finish the whole task become 0, and
      so do shares of links that cannot finish it (rate 0, e.g. no power, or d / rate
      overflowing; rates are taken with the capped powers, every given power interfering,
      which only overestimates interference). Each user's row, local share included, is
      renormalised to 1. A user left with nothing goes to
      :func:`fallback_choice` (local if it has a CPU, else its strongest link) at p_max.
    - power: each user's row scaled DOWN to p_max first (scaling up would raise the
      interference others hear), then 0 wherever nothing is offloaded (it would only
      interfere); a fallback link gets p_max.
    - cpu: the KKT split when ``cpu_share`` is None. Otherwise the given shares on carrying
      links, carrying links whose share cannot finish filled in by KKT, each server's
      shares scaled to exactly its capacity (idle CPU only adds delay); if scaling starved
      a link again (a huge share next to a tiny one), that server's shares are averaged
      with the KKT split, so every carrying link keeps at least half its KKT share.
    - last, any user whose delay is still over DELAY_LIMIT (the fallbacks' interference
      can starve someone at float64's edges) is moved to its fallback, until none is left;
      safe fallbacks cannot be starved, so this ends after at most U rounds (normally 0).

    The result is feasible with finite delay whenever every user has a safe option
    (:func:`safe_options`), which holds for every batch :func:`normalise` returns.
    """
    batch = batch.to(torch.float64)
    fallback = fallback_choice(batch)
    # Capped first, so usability is judged on the powers actually sent; capping can make a
    # small power subnormal, and cleaning again silences it.
    power = _clean(_cap_power(batch, _clean(power)))
    offload, local = _usable_shares(batch, _clean(offload), _clean(local_offload), power)
    stranded = (segment_sum(offload, batch.link_user, batch.num_users) + local) <= 0
    moved = torch.zeros_like(stranded)
    given = None if cpu_share is None else _clean(cpu_share)
    while True:
        offload, local, power = _send_to_fallback(batch, offload, local, power, stranded, fallback)
        moved |= stranded
        power = _cap_power(batch, power * (offload > 0))
        allocation = Allocation(offload, power, _feasible_cpu(batch, offload, given), local)
        stranded = ~(user_delays(batch, allocation).per_user <= DELAY_LIMIT) & ~moved
        if not bool(stranded.any()):
            return allocation


def _cap_power(batch: Batch, power: torch.Tensor) -> torch.Tensor:
    """[E] each user's powers scaled down to sum to at most p_max."""
    return _rescale(power, batch.link_user, batch.num_users, batch.per_user(batch.p_max), only_down=True)


def _usable_shares(
    batch: Batch, offload: torch.Tensor, local: torch.Tensor, power: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Cleaned shares with unusable ones dropped, rows renormalised to 1 (or all 0)."""
    task = batch.task_size[batch.link_user]
    offload = offload * _can_finish(task, transmission_rates(batch, power))
    local_cycles = batch.per_user(batch.cycles_per_bit) * batch.task_size
    local = local * _can_finish(local_cycles, batch.local_cpu)
    users = batch.num_users
    peak = _peak(offload, batch.link_user, users, extra=local)
    offload, local = offload / peak[batch.link_user], local / peak
    row = segment_sum(offload, batch.link_user, users) + local
    row = torch.where(row > 0, row, torch.ones_like(row))
    return offload / row[batch.link_user], local / row


def _send_to_fallback(
    batch: Batch,
    offload: torch.Tensor,
    local: torch.Tensor,
    power: torch.Tensor,
    users: torch.Tensor,
    fallback: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Users ``users`` [U] bool get their whole task on ``fallback`` [U], at p_max."""
    if not bool(users.any()):
        return offload, local, power
    one_hot, one_local = _one_hot(batch, fallback)
    mine = users[batch.link_user]
    offload = torch.where(mine, one_hot, offload)
    power = torch.where(mine, one_hot * batch.per_link(batch.p_max), power)
    return offload, torch.where(users, one_local, local), power


def _feasible_cpu(batch: Batch, offload: torch.Tensor, given: torch.Tensor | None) -> torch.Tensor:
    """[E] CPU shares for ``offload`` [E] under the rules of :func:`make_feasible`."""
    kkt = kkt_cpu_split(batch, offload)
    if given is None:
        return kkt
    carries = offload > 0
    cycles = batch.per_link(batch.cycles_per_bit) * batch.task_size[batch.link_user] * offload
    cpu = given * carries
    cpu = torch.where(carries & ~_can_finish(cycles, cpu), kkt, cpu)
    cpu = _rescale(cpu, batch.link_server, batch.num_servers, batch.cpu, only_down=False)
    starved = carries & ~_can_finish(cycles, cpu)
    if bool(starved.any()):
        hit = segment_max(starved.to(cpu.dtype), batch.link_server, batch.num_servers, empty=0.0) > 0
        cpu = torch.where(hit[batch.link_server], (cpu + kkt) / 2, cpu)
    return cpu
