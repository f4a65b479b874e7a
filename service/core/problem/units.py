"""Canonical units: every cell mapped to the same numeric range, robustly across float64.

Canonical units (per scenario): bandwidth 1, cycles per bit 1, p_max 1, noise power 1;
gain = the full-power SNR g p_max / sigma2; task = d / task_unit with task_unit = 2 x the
scenario's mean task; cpu and local_cpu divided by c b. A canonical delay is the true delay
times b / task_unit (:attr:`Scale.delay_unit` = task_unit / b), so the optimal proportions
are unchanged; :func:`denormalise` multiplies power by p_max and cpu by c b.

Products and ratios that could overflow or underflow are formed from mantissas and
exponents separately (:func:`_times`), and the mean task as peak x mean(d / peak), so no
intermediate leaves float64 unless the canonical value itself does.

**Criteria.** A quantity is *representable* when it is a normal float64 (finite and
>= 2.2e-308: subnormals have lost precision). :func:`normalise` raises
:class:`NumericalRangeError`, checking in this order, the first of:

1. params: a parameter b, c, p_max or sigma2 that is not a normal positive float (every
   product with it loses precision; a subnormal p_max cannot express any power split);
   then, named by its own entity, any task_size, cpu or gain that is not finite and > 0,
   or local_cpu that is not finite and >= 0. Subnormal task sizes, CPUs and gains are
   accepted: only their canonical ratios must be representable;
2. user task_size: a canonical task that is not representable (a task more than ~1e308
   times smaller than the scenario's largest);
3. server cpu: a canonical cpu f / (c b) that is not representable;
4. user local_cpu: a canonical local CPU that overflows;
5. link gain: a canonical gain g p_max / sigma2 that overflows;
6. server gain: a server whose canonical gains sum to more than float64 holds (the total
   received power, at full power, overflows);
7. user (quantity "gain", "cpu" or "local_cpu"): a user with no safe option in the
   canonical cell (:func:`feasibility.safe_options`: an option whose delay stays at most
   DELAY_LIMIT = 1e300 canonical units whatever the others do). "local_cpu" when the user
   has no links, "cpu" when some link's transmission would do but the computing delay
   is too large, else "gain". This refuses a few cells that exact arithmetic could still
   serve (a user whose only server also hears a user 1e300 times louder would need power
   control over 300 orders of magnitude); in exchange, every accepted cell has a
   finite-delay answer that :func:`feasibility.make_feasible` always reaches.

**Unusable options are dropped, not errors.** A link whose canonical gain is not
representable, or whose delay with the whole task, alone on its server at full power and
with the server's whole CPU, exceeds DELAY_LIMIT, can never serve a task and is left out of
the canonical batch; :attr:`Scale.link_index` maps canonical links back to the original
ones and :func:`denormalise` gives dropped links 0. A local CPU whose canonical value is
not representable or gives c d / f_loc > DELAY_LIMIT is set to 0 (no local CPU) in the
canonical batch. In cells away from float64's edges nothing is dropped.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import NoReturn

import torch

from .compiled_units import fast_canonical_values, raw_units
from .feasibility import DELAY_LIMIT, worst_case_delays
from .objective import DelayReport
from .objective import scaled as _times
from .physics import rate
from .segment import segment_max, segment_sum
from .types import Allocation, Batch

# The smallest normal float64: below it a value has lost precision (or is 0).
TINY = torch.finfo(torch.float64).tiny
# Canonical values in this range can never reach a criterion below (see _fast_normalise).
SAFE_LOW, SAFE_HIGH = 1e-60, 1e60
# The smallest delay reported: 2^-1044 (5.3e-315), a subnormal whose spacing is still 2^-30
# (1e-9, the feasibility checks' tolerance) of its value. Below it a delay is mostly rounding.
DELAY_FLOOR = TINY * 2.0**-22


class NumericalRangeError(ValueError):
    """A cell that float64 cannot represent faithfully in canonical units.

    ``entity`` is "user", "server", "link" or "params"; ``index`` is the entity's index
    within its scenario (None for params); ``quantity`` names the input at fault
    ("task_size", "cpu", "local_cpu", "gain", "p_max", "noise_power", "cycles_per_bit",
    "bandwidth"); ``scenario`` is the scenario's index in the batch; ``message`` is for
    people.
    """

    def __init__(self, entity: str, index: int | None, quantity: str, message: str, scenario: int = 0) -> None:
        super().__init__(message)
        self.entity, self.index, self.quantity, self.message, self.scenario = entity, index, quantity, message, scenario

    def __reduce__(self) -> tuple:
        # Pickled with every field, so it crosses to and from solver processes intact.
        return (type(self), (self.entity, self.index, self.quantity, self.message, self.scenario))


def _representable(values: torch.Tensor) -> torch.Tensor:
    return torch.isfinite(values) & (values >= TINY)


@dataclass(frozen=True)
class Scale:
    """How a batch was mapped to canonical units.

    Per scenario [B]: ``task_peak`` (largest task) and ``task_mean_ratio`` (mean of
    d / task_peak), so task_unit = 2 task_peak task_mean_ratio without overflow; the
    scenario's own ``bandwidth``, ``cycles_per_bit`` and ``p_max``. Per canonical link [E']:
    ``link_index`` (its global index in the original batch) and ``link_scenario``;
    ``num_links`` is the original E and ``link_offsets`` [B + 1] the original offsets.
    """

    task_peak: torch.Tensor
    task_mean_ratio: torch.Tensor
    bandwidth: torch.Tensor
    cycles_per_bit: torch.Tensor
    p_max: torch.Tensor
    link_index: torch.Tensor
    link_scenario: torch.Tensor
    link_offsets: torch.Tensor
    num_links: int

    @property
    def task_unit(self) -> torch.Tensor:
        """[B] 2 x the mean task (inf only where that exceeds float64)."""
        return _times(2 * self.task_mean_ratio, (self.task_peak,))

    @property
    def delay_unit(self) -> torch.Tensor:
        """[B] task_unit / b: a canonical delay times this is the true delay in seconds
        (inf only where the unit itself exceeds float64)."""
        return _times(2 * self.task_mean_ratio, (self.task_peak,), (self.bandwidth,))

    def true_delay(self, canonical: torch.Tensor, scenario: torch.Tensor | None = None) -> torch.Tensor:
        """Canonical delays -> seconds, without an overflowing intermediate. ``canonical``
        is [B] (one per scenario) or any shape with ``scenario`` naming each value's scenario."""
        index = torch.arange(self.p_max.shape[0]) if scenario is None else scenario
        return _times(canonical, (2 * self.task_mean_ratio[index], self.task_peak[index]), (self.bandwidth[index],))


def _first(bad: torch.Tensor) -> int | None:
    found = torch.nonzero(bad).flatten()
    return int(found[0]) if found.numel() else None


def _raise_at(
    index: int, entity: str, quantity: str, owner: torch.Tensor, offsets: torch.Tensor, reason: str
) -> NoReturn:
    """Raise for the entity with global index ``index`` (``owner`` maps it to its scenario)."""
    scenario = int(owner[index])
    local = index - int(offsets[scenario])
    raise NumericalRangeError(entity, local, quantity, f"{entity} {local} of scenario {scenario}: {reason}", scenario)


def _raise_first(
    bad: torch.Tensor,
    entity: str,
    quantity: str,
    owner: torch.Tensor,
    offsets: torch.Tensor,
    describe: Callable[[int], str],
) -> None:
    """Raise for the first True of ``bad`` [global indices], described by ``describe(index)``."""
    index = _first(bad)
    if index is not None:
        _raise_at(index, entity, quantity, owner, offsets, describe(index))


def _check_params(batch: Batch) -> None:
    for name in ("bandwidth", "cycles_per_bit", "p_max", "noise_power"):
        values = getattr(batch, name)
        scenario = _first(~_representable(values))
        if scenario is not None:
            raise NumericalRangeError(
                "params",
                None,
                name,
                f"params.{name} of scenario {scenario} is {float(values[scenario])!r}, not a normal positive float64",
                scenario,
            )
    for entity, name, values, owner, offsets in (
        ("user", "task_size", batch.task_size, batch.user_scenario, batch.user_offsets),
        ("server", "cpu", batch.cpu, batch.server_scenario, batch.server_offsets),
        ("link", "gain", batch.gain, batch.link_scenario, batch.link_offsets),
    ):
        index = _first(~(torch.isfinite(values) & (values > 0)))
        if index is not None:
            _raise_at(index, entity, name, owner, offsets, f"{name} {float(values[index])!r} is not finite and > 0")
    _raise_first(
        ~(torch.isfinite(batch.local_cpu) & (batch.local_cpu >= 0)),
        "user",
        "local_cpu",
        batch.user_scenario,
        batch.user_offsets,
        lambda i: f"local_cpu {float(batch.local_cpu[i])!r} is not finite and >= 0",
    )


def _task_values(batch: Batch) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(task [U], task_peak [B], task_mean_ratio [B]) with task = d / (2 peak mean_ratio), unchecked."""
    scenarios = batch.num_scenarios
    peak = segment_max(batch.task_size, batch.user_scenario, scenarios)
    peak = torch.where(torch.isfinite(peak), peak, torch.ones_like(peak))  # a scenario without users
    ratio = batch.task_size / batch.per_user(peak)
    counts = (batch.user_offsets[1:] - batch.user_offsets[:-1]).clamp(min=1).to(ratio.dtype)
    mean_ratio = segment_sum(ratio, batch.user_scenario, scenarios) / counts
    return ratio / batch.per_user(2 * mean_ratio), peak, mean_ratio


def _cpu_values(batch: Batch) -> tuple[torch.Tensor, torch.Tensor]:
    """(cpu [S], local_cpu [U]) divided by c b, unchecked."""
    cycle_rate = (batch.cycles_per_bit, batch.bandwidth)
    cpu = _times(batch.cpu, divisors=[v[batch.server_scenario] for v in cycle_rate])
    return cpu, _times(batch.local_cpu, divisors=[v[batch.user_scenario] for v in cycle_rate])


def _gain_values(batch: Batch) -> torch.Tensor:
    """[E] canonical gains g p_max / sigma2, unchecked."""
    scenario = batch.link_scenario
    return _times(batch.gain, (batch.p_max[scenario],), (batch.noise_power[scenario],))


def _canonical_tasks(batch: Batch) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(task [U], task_peak [B], task_mean_ratio [B]) with task = d / (2 peak mean_ratio)."""
    task, peak, mean_ratio = _task_values(batch)
    _raise_first(
        ~_representable(task),
        "user",
        "task_size",
        batch.user_scenario,
        batch.user_offsets,
        lambda i: (
            f"task_size {float(batch.task_size[i])!r} is too small next to the scenario's largest "
            f"task {float(peak[batch.user_scenario[i]])!r}: its canonical size underflows float64"
        ),
    )
    return task, peak, mean_ratio


def _canonical_cpus(batch: Batch, task: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(cpu [S], local_cpu [U]) divided by c b; unusable local CPUs become 0."""
    cpu, local = _cpu_values(batch)
    _raise_first(
        ~_representable(cpu),
        "server",
        "cpu",
        batch.server_scenario,
        batch.server_offsets,
        lambda j: (
            f"cpu {float(batch.cpu[j])!r} divided by cycles_per_bit x bandwidth "
            f"is {float(cpu[j])!r}, outside float64's normal range"
        ),
    )
    _raise_first(
        torch.isinf(local),
        "user",
        "local_cpu",
        batch.user_scenario,
        batch.user_offsets,
        lambda i: f"local_cpu {float(batch.local_cpu[i])!r} divided by cycles_per_bit x bandwidth overflows float64",
    )
    usable = _representable(local) & (task / local.clamp(min=TINY) <= DELAY_LIMIT)
    return cpu, torch.where(usable, local, torch.zeros_like(local))


def _canonical_gains(
    batch: Batch, task: torch.Tensor, cpu: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(gain [E], usable [E] bool, alone_transmission [E]): canonical gains, which links can
    serve a task at all, and the whole-task transmission delay alone at full power."""
    scenario = batch.link_scenario
    gain = _gain_values(batch)
    _raise_first(
        torch.isinf(gain),
        "link",
        "gain",
        scenario,
        batch.link_offsets,
        lambda e: f"gain {float(batch.gain[e])!r} x p_max / noise_power overflows float64 (an SNR above 1e308)",
    )
    own_task = task[batch.link_user]
    alone_transmission = own_task / rate(1.0, gain)  # canonical band: b = 1
    alone = alone_transmission + own_task / cpu[batch.link_server]
    return gain, _representable(gain) & (alone <= DELAY_LIMIT), alone_transmission


def _subset_offsets(keep: torch.Tensor, owner: torch.Tensor, scenarios: int) -> torch.Tensor:
    offsets = torch.zeros(scenarios + 1, dtype=torch.int64)
    offsets[1:] = torch.cumsum(segment_sum(keep.to(torch.int64), owner, scenarios), 0)
    return offsets


def normalise(batch: Batch) -> tuple[Batch, Scale]:
    """Map ``batch`` to canonical units (module docstring): (canonical Batch, Scale).

    Raises :class:`NumericalRangeError` on the criteria of the module docstring. The
    canonical batch has the same users and servers, in the same order, and the usable
    links only (``Scale.link_index``); post-processing can therefore never choose an
    unusable link. Every canonical task, cpu and gain is a normal positive float64, every
    local_cpu is 0 or normal positive, and every user has a safe option.
    """
    batch = batch.to(torch.float64)
    return _fast_normalise(batch) or _robust_normalise(batch)


def _fast_normalise(batch: Batch) -> tuple[Batch, Scale] | None:
    """:func:`normalise` of a float64 batch whose canonical values all lie in the safe range
    [SAFE_LOW, SAFE_HIGH] (with normal positive params and positive tasks), else None.

    In that range no criterion of the module docstring can fire and nothing is dropped. For
    up to 1e9 links: a worst-case SINR is at least SAFE_LOW / (1e9 SAFE_HIGH + 1) > 1e-130, so a
    whole task's transmission takes under SAFE_HIGH x 1e130 = 1e190; half a KKT share is at
    least SAFE_LOW sqrt(SAFE_LOW) / (2e9 sqrt(SAFE_HIGH)) > 1e-130 of the CPU, so computing
    takes under 1e190 too; local computing under 1e120; every server's gains sum to under
    1e70. All far below DELAY_LIMIT, so the robust path (:func:`_robust_normalise`, tested
    equal) would return exactly this; skipping its checks saves most of the cost. On the CPU
    the canonical values come from one compiled pass (:mod:`.compiled_units`, the bits of
    :func:`_tensor_fast_normalise`).
    """
    if batch.task_size.device.type != "cpu":
        return _tensor_fast_normalise(batch)
    values = fast_canonical_values(batch, TINY, SAFE_LOW, SAFE_HIGH)
    if values is None:
        return None
    task, peak, mean_ratio, cpu, local, gain = values
    return _fast_batch(batch, task, peak, mean_ratio, cpu, local, gain)


def _tensor_fast_normalise(batch: Batch) -> tuple[Batch, Scale] | None:
    """:func:`_fast_normalise` in tensor operations: the reference of its compiled kernel
    (:mod:`.compiled_units`, the same bits), and the path of a batch on another device."""
    params = torch.cat([batch.bandwidth, batch.cycles_per_bit, batch.p_max, batch.noise_power])
    if not bool(_representable(params).all()) or not bool((batch.task_size > 0).all()):
        return None
    task, peak, mean_ratio = _task_values(batch)
    cpu, local = _cpu_values(batch)
    gain = _gain_values(batch)
    # A device without a CPU (0) is fine; any other local value must be in range too.
    values = torch.cat([task, cpu, gain, torch.where(batch.local_cpu == 0, 1.0, local)])
    if not bool(((values >= SAFE_LOW) & (values <= SAFE_HIGH)).all()):
        return None
    return _fast_batch(batch, task, peak, mean_ratio, cpu, local, gain)


def _fast_batch(
    batch: Batch,
    task: torch.Tensor,
    peak: torch.Tensor,
    mean_ratio: torch.Tensor,
    cpu: torch.Tensor,
    local: torch.Tensor,
    gain: torch.Tensor,
) -> tuple[Batch, Scale]:
    """The canonical batch and scale of the fast path, from its canonical values."""
    ones = torch.ones(batch.num_scenarios, dtype=torch.float64)
    canonical = Batch(
        task,
        cpu,
        local,
        batch.link_user,
        batch.link_server,
        gain,
        batch.user_scenario,
        batch.server_scenario,
        batch.link_scenario,
        ones,
        ones.clone(),
        ones.clone(),
        ones.clone(),
        batch.user_offsets,
        batch.server_offsets,
        batch.link_offsets,
    )
    every_link = torch.arange(batch.num_links)
    scale = Scale(
        peak,
        mean_ratio,
        batch.bandwidth,
        batch.cycles_per_bit,
        batch.p_max,
        every_link,
        batch.link_scenario,
        batch.link_offsets,
        batch.num_links,
    )
    return canonical, scale


def _robust_normalise(batch: Batch) -> tuple[Batch, Scale]:
    """:func:`normalise` of a float64 batch by the criteria of the module docstring, checked in order."""
    _check_params(batch)
    scenarios = batch.num_scenarios
    task, peak, mean_ratio = _canonical_tasks(batch)
    cpu, local = _canonical_cpus(batch, task)
    gain, keep, alone_transmission = _canonical_gains(batch, task, cpu)
    kept = torch.nonzero(keep).flatten()
    servers = batch.link_server[kept]
    total = segment_sum(gain[kept], servers, batch.num_servers)
    _raise_first(
        torch.isinf(total),
        "server",
        "gain",
        batch.server_scenario,
        batch.server_offsets,
        lambda j: "its canonical gains (full-power SNRs) sum to more than float64 holds",
    )
    ones = torch.ones(scenarios, dtype=torch.float64)
    canonical = Batch(
        task,
        cpu,
        local,
        batch.link_user[kept],
        servers,
        gain[kept],
        batch.user_scenario,
        batch.server_scenario,
        batch.link_scenario[kept],
        ones,
        ones.clone(),
        ones.clone(),
        ones.clone(),
        batch.user_offsets,
        batch.server_offsets,
        _subset_offsets(keep, batch.link_scenario, scenarios),
    )
    _check_users(batch, canonical, kept, alone_transmission)
    scale = Scale(
        peak,
        mean_ratio,
        batch.bandwidth,
        batch.cycles_per_bit,
        batch.p_max,
        kept,
        canonical.link_scenario,
        batch.link_offsets,
        batch.num_links,
    )
    return canonical, scale


def _check_users(batch: Batch, canonical: Batch, kept: torch.Tensor, alone_transmission: torch.Tensor) -> None:
    """Raise for the first user of the canonical batch without a safe option."""
    transmission, computing, local = worst_case_delays(canonical)
    users = batch.num_users
    safe = (
        segment_max(
            ((transmission + computing) <= DELAY_LIMIT).to(torch.float64), canonical.link_user, users, empty=0.0
        )
        > 0
    )
    hopeless = ~(safe | (local <= DELAY_LIMIT))
    if not bool(hopeless.any()):
        return
    # Which side fails: a link whose transmission alone would do points at the CPU.
    transmits = alone_transmission <= DELAY_LIMIT
    transmits[kept] = transmission <= DELAY_LIMIT
    any_transmits = segment_max(transmits.to(torch.float64), batch.link_user, users, empty=0.0) > 0
    linked = segment_max(torch.ones_like(batch.gain), batch.link_user, users, empty=0.0) > 0
    index = int(torch.nonzero(hopeless).flatten()[0])
    quantity = "local_cpu" if not bool(linked[index]) else "cpu" if bool(any_transmits[index]) else "gain"
    reason = {
        "local_cpu": "it has no link and its local CPU is too slow for float64",
        "cpu": "every link's computing delay exceeds 1e300 canonical units and it has no usable local CPU",
        "gain": "every link's rate is too low for float64 (the delay would exceed 1e300 canonical units "
        "even at full power, under full-power interference) and it has no usable local CPU",
    }[quantity]
    _raise_at(index, "user", quantity, batch.user_scenario, batch.user_offsets, reason)


def denormalise(allocation: Allocation, scale: Scale) -> Allocation:
    """Map a canonical allocation (canonical links [E'], users [U]) back to the original
    batch's links [E] and units: power x p_max, cpu x c b, dropped links 0.

    Raises :class:`NumericalRangeError` (entity "link", quantity "power" or "cpu") if a
    positive canonical value becomes 0 or inf in the original units.
    """
    scenario = scale.link_scenario
    offload = allocation.offload.detach().to(torch.float64)
    canonical_power = allocation.power.detach().to(torch.float64)
    canonical_cpu = allocation.cpu_share.detach().to(torch.float64)
    if canonical_power.device.type == "cpu":  # one compiled pass, the same bits
        power, cpu, lost_power, lost_cpu = raw_units(
            canonical_power, canonical_cpu, scenario, scale.p_max, scale.cycles_per_bit, scale.bandwidth
        )
    else:
        power, cpu = _tensor_raw_units(canonical_power, canonical_cpu, scale)
        lost_power, lost_cpu = (
            _first((canonical > 0) & ~((value > 0) & torch.isfinite(value)))
            for canonical, value in ((canonical_power, power), (canonical_cpu, cpu))
        )
    for name, canonical, value, lost in (
        ("power", allocation.power, power, lost_power),
        ("cpu", allocation.cpu_share, cpu, lost_cpu),
    ):
        if lost is not None:
            owner = int(scenario[lost])
            index = int(scale.link_index[lost] - scale.link_offsets[owner])
            raise NumericalRangeError(
                "link",
                index,
                name,
                f"link {index} of scenario {owner}: {name} "
                f"{float(canonical[lost])!r} in canonical units is {float(value[lost])!r} "
                "in the cell's own units",
                owner,
            )

    def spread(values: torch.Tensor) -> torch.Tensor:
        if scale.link_index.shape[0] == scale.num_links:  # nothing was dropped
            return values
        out = torch.zeros(scale.num_links, dtype=torch.float64)
        out[scale.link_index] = values
        return out

    return Allocation(spread(offload), spread(power), spread(cpu), allocation.local_offload.detach().to(torch.float64))


def _tensor_raw_units(power: torch.Tensor, cpu: torch.Tensor, scale: Scale) -> tuple[torch.Tensor, torch.Tensor]:
    """Canonical powers and CPU shares [E'] in raw units, in tensor operations: the reference
    of :func:`.compiled_units.raw_units` (the same bits), and the path off the CPU."""
    scenario = scale.link_scenario
    return (
        _times(power, (scale.p_max[scenario],)),
        _times(cpu, (scale.cycles_per_bit[scenario], scale.bandwidth[scenario])),
    )


def delay_range_error(report: DelayReport) -> NumericalRangeError | None:
    """The error of an answer whose delays, in the cell's own units (seconds), float64
    cannot hold, or None when they are representable.

    Canonical units keep the solvers' arithmetic in range, but the true delay is the
    canonical one times task_unit / b, which can still overflow (task_size 1e308) or
    underflow (a subnormal task_size): a served user's delay or the users' total that is
    not finite, or a user's delay below :data:`DELAY_FLOOR` (0 at worst), cannot be
    reported faithfully. The delay scales with the task, so the user's task_size is named.
    """
    delay = report.per_user
    if delay.numel() == 0:
        return None
    values = delay.detach().numpy() if delay.device.type == "cpu" else None
    # The common case in a few numpy operations (each a tenth of a torch one's overhead): every
    # delay finite and at least DELAY_FLOOR, and small enough that no order of summing them
    # can overflow; anything else is judged below.
    if values is not None and bool((values >= DELAY_FLOOR).all()) and float(values.max()) * values.size < 1e307:
        return None
    overflow = _first(~torch.isfinite(delay))
    if overflow is not None:
        return NumericalRangeError(
            "user",
            overflow,
            "task_size",
            f"user {overflow}: its delay in the cell's own units (seconds) overflows float64",
        )
    if not bool(torch.isfinite(delay.sum())):
        largest = int(torch.argmax(delay))
        return NumericalRangeError(
            "user",
            largest,
            "task_size",
            f"user {largest}: the users' total delay overflows float64 (this user's is {float(delay[largest])!r} s)",
        )
    underflow = _first(delay < DELAY_FLOOR)
    if underflow is not None:
        return NumericalRangeError(
            "user",
            underflow,
            "task_size",
            f"user {underflow}: its delay {float(delay[underflow])!r} s underflows float64 (below "
            f"{DELAY_FLOOR!r} s it is mostly rounding; the task is too small for the cell's rates and CPUs)",
        )
    return None
