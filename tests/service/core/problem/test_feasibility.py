import math
import random

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from service.core.problem.feasibility import (
    allocation_from_choice,
    fallback_choice,
    feasibility_violations,
    make_feasible,
    safe_options,
)
from service.core.problem.objective import evaluate, kkt_cpu_split, user_delays
from service.core.problem.types import LOCAL, Allocation, Params, Scenario
from tests.service.core.problem.cells import random_batch
from tests.service.core.problem.test_objective import ALLOCATION_A, hand_cell, tensor

NAN, INF = math.nan, math.inf
PROPERTY = settings(max_examples=40, deadline=None)


def test_a_feasible_allocation_has_no_violations():
    assert feasibility_violations(hand_cell(), ALLOCATION_A) == []


def changed(**values) -> Allocation:
    fields = {name: getattr(ALLOCATION_A, name).clone() for name in ("offload", "power", "cpu_share", "local_offload")}
    for name, (index, value) in values.items():
        fields[name][index] = value
    return Allocation(**fields)


@pytest.mark.parametrize(
    "allocation, expected",
    [
        (
            Allocation(tensor(1, 0, 1), tensor(1, 0, 1, 0), tensor(2, 0, 1, 0), tensor(0, 0, 1)),
            "offload has shape (3,), expected (4,)",
        ),
        (changed(power=(1, NAN)), "power has non-finite values"),
        (changed(cpu_share=(1, -0.5)), "cpu_share has negative values"),
        (changed(offload=(0, 0.5)), "user 0 offload sums to 0.5, expected 1"),
        (changed(power=(2, 1.5)), "user 1 power sums to 1.5 > p_max 1.0"),
        (changed(cpu_share=(1, 0.5)), "server 0 cpu sums to 2.5 > capacity 2.0"),
        # u0: half local (it has no local CPU) and half on e0.
        (changed(offload=(0, 0.5), local_offload=(0, 0.5)), "user 0 has a local share but no local CPU"),
        (changed(power=(2, 0.0)), "user 1 has delay inf"),
    ],
)
def test_each_violation_is_named(allocation, expected):
    problems = feasibility_violations(hand_cell(), allocation)
    assert any(problem.startswith(expected) for problem in problems), problems


def test_offload_sums_within_the_tolerance_pass():
    assert feasibility_violations(hand_cell(), changed(offload=(0, 1 - 1e-12))) == []
    assert feasibility_violations(hand_cell(), changed(offload=(0, 1 - 1e-6))) != []


@pytest.mark.parametrize("users, rest", [(8, "... and 3 more users"), (6, "... and 1 more user")])
def test_many_offenders_are_counted_not_listed(users, rest):
    cell = Scenario.from_links([1.0] * users, [1.0], list(range(users)), [0] * users, [1.0] * users)
    half = torch.full((users,), 0.5, dtype=torch.float64)
    zeros = torch.zeros(users, dtype=torch.float64)
    problems = feasibility_violations(cell, Allocation(half, half / users, half / 4, zeros))
    assert problems == [f"user {i} offload sums to 0.5, expected 1" for i in range(5)] + [rest]


def garbage(rng: random.Random, size: int, extreme: bool = True) -> torch.Tensor:
    """[size] network-like output with NaN, infinities, negatives and (if ``extreme``) huge and tiny values."""
    pool = [NAN, INF, -INF, -1.0, 0.0, 0.0] + ([1e-320, 1e-300, 1e300, 1e308] if extreme else [])
    return torch.tensor(
        [rng.choice(pool) if rng.random() < 0.4 else rng.uniform(0.0, 2.0) for _ in range(size)], dtype=torch.float64
    )


@PROPERTY
@given(seed=st.integers(0, 2**31), scenarios=st.integers(1, 3), with_cpu=st.booleans())
def test_make_feasible_repairs_any_output(seed, scenarios, with_cpu):
    batch = random_batch(seed, scenarios)
    rng = random.Random(seed + 4)
    cpu = garbage(rng, batch.num_links) if with_cpu else None
    allocation = make_feasible(
        batch, garbage(rng, batch.num_links), garbage(rng, batch.num_users), garbage(rng, batch.num_links), cpu
    )
    for b in range(batch.num_scenarios):
        assert feasibility_violations(batch.scenario(b), allocation.scenario(batch, b)) == []
    # No power is wasted on links that carry nothing.
    assert bool((allocation.power[allocation.offload == 0] == 0).all())


@PROPERTY
@given(seed=st.integers(0, 2**31), scenarios=st.integers(1, 3))
def test_make_feasible_keeps_a_feasible_allocation(seed, scenarios):
    batch = random_batch(seed, scenarios)
    rng = random.Random(seed + 5)
    offload = torch.tensor([rng.uniform(0.1, 1.0) for _ in range(batch.num_links)], dtype=torch.float64)
    local = torch.tensor([rng.uniform(0.1, 1.0) for _ in range(batch.num_users)], dtype=torch.float64)
    local = local * batch.has_local
    row = torch.zeros(batch.num_users, dtype=torch.float64).index_add_(0, batch.link_user, offload) + local
    offload, local = offload / row[batch.link_user], local / row
    power = torch.tensor([rng.uniform(0.1, 0.3) for _ in range(batch.num_links)], dtype=torch.float64)
    power = power * batch.per_link(batch.p_max)
    cpu = kkt_cpu_split(batch, offload)
    repaired = make_feasible(batch, offload, local, power, cpu)
    for name, value in (("offload", offload), ("local_offload", local), ("power", power), ("cpu_share", cpu)):
        assert getattr(repaired, name).tolist() == pytest.approx(value.tolist(), rel=1e-12, abs=1e-300), name


def test_make_feasible_rules_by_hand():
    batch = hand_cell().as_batch()
    # u0: all NaN and no local CPU -> whole on its only link e0 at p_max.
    # u1: offload [3, 1] with powers [2, 2] -> shares [.75, .25], powers scaled to [.5, .5].
    # u2: offload 0 on e3 with power 5, local share 2 -> whole local, e3 silent.
    allocation = make_feasible(batch, tensor(NAN, 3, 1, 0), tensor(0, 0, 2), tensor(NAN, 2, 2, 5))
    assert allocation.offload.tolist() == [1.0, 0.75, 0.25, 0.0]
    assert allocation.local_offload.tolist() == [0.0, 0.0, 1.0]
    assert allocation.power.tolist() == [1.0, 0.5, 0.5, 0.0]
    assert allocation.cpu_share.tolist() == pytest.approx(kkt_cpu_split(batch, allocation.offload).tolist(), rel=1e-15)


def test_make_feasible_drops_links_that_cannot_finish():
    batch = hand_cell().as_batch()
    # u1 offloads [.5, .5] but has no power on e2: e2 is dropped, e1 gets the whole task.
    # u2 has nothing usable and a local CPU: it goes local (its fallback) rather than to e3.
    allocation = make_feasible(batch, tensor(1, 0.5, 0.5, 0), tensor(0, 0, 0), tensor(1, 1, 0, 0))
    assert allocation.offload.tolist() == [1.0, 1.0, 0.0, 0.0]
    assert allocation.local_offload.tolist() == [0.0, 0.0, 1.0]


def test_given_cpu_is_scaled_to_capacity_and_starved_links_filled_by_kkt():
    batch = hand_cell().as_batch()
    offload, local, power = tensor(1, 0.5, 0.5, 0), tensor(0, 0, 1), tensor(1, 0.5, 0.5, 0)
    # s0: given [1, 0.5] sums to 1.5 < 2: scaled up by 4/3 to [4/3, 2/3].
    # s1: e2 carries with no CPU: filled by KKT (its whole capacity 1), nothing to scale.
    allocation = make_feasible(batch, offload, local, power, tensor(1, 0.5, 0, 7))
    assert allocation.cpu_share.tolist() == pytest.approx([4 / 3, 2 / 3, 1.0, 0.0], rel=1e-15)
    # A huge given share next to a starved link: the starved one keeps at least half its KKT share.
    allocation = make_feasible(batch, offload, local, power, tensor(1e308, 0, 1, 0))
    kkt = kkt_cpu_split(batch, allocation.offload)
    assert float(allocation.cpu_share[1]) >= float(kkt[1]) / 2
    assert feasibility_violations(hand_cell(), allocation) == []


def drowned_cell(quiet_gain: float | None) -> Scenario:
    """sigma2 = 1: u0 hears s0 at SNR 1e200; u1 hears s0 at 1e-110 (under u0's full power its
    SINR is 1e-310 and its rate underflows) and, if given, the quiet s1 at ``quiet_gain``."""
    users, servers, gains = [0, 1], [0, 0], [1e200, 1e-110]
    if quiet_gain is not None:
        users, servers, gains = [*users, 1], [*servers, 1], [*gains, quiet_gain]
    return Scenario.from_links([0.5, 0.5], [1.0, 1.0], users, servers, gains, Params(noise_power=1.0))


def test_safe_options_and_fallbacks():
    cell = drowned_cell(1e-200)
    link_safe, local_safe = safe_options(cell.as_batch())
    # u1 on s0 under u0's full power: rate ~ 1e-310 / ln 2, 0.5 / rate overflows. Alone on s1:
    # rate 1e-200 / ln 2, delay ~3.5e199 <= 1e300.
    assert link_safe.tolist() == [True, False, True]
    assert local_safe.tolist() == [False, False]
    assert fallback_choice(cell.as_batch()).tolist() == [0, 2]
    assert fallback_choice(hand_cell().as_batch()).tolist() == [0, 2, LOCAL]
    # Without a safe link the strongest one is the fallback (a cell normalise refuses).
    assert fallback_choice(drowned_cell(None).as_batch()).tolist() == [0, 1]


def test_make_feasible_rescues_a_user_starved_by_a_fallback():
    # u0's output is NaN, so it falls back to s0 at full power; that drowns u1's share on s0,
    # so u1 is moved to its own fallback, the quiet s1.
    cell = drowned_cell(1e-200)
    allocation = make_feasible(cell.as_batch(), tensor(NAN, 1, 0), tensor(0, 0), tensor(NAN, 1, 0))
    assert allocation.offload.tolist() == [1.0, 0.0, 1.0]
    assert allocation.power.tolist() == [1.0, 0.0, 1.0]
    assert feasibility_violations(cell, allocation) == []


def test_allocation_from_choice():
    allocation = allocation_from_choice(hand_cell().as_batch(), torch.tensor([0, 2, LOCAL]))
    assert allocation.offload.tolist() == [1.0, 0.0, 1.0, 0.0]
    assert allocation.local_offload.tolist() == [0.0, 0.0, 1.0]
    assert allocation.power.tolist() == [1.0, 0.0, 1.0, 0.0]
    # KKT with one user per server: each gets its server's capacity. Same as ALLOCATION_A.
    assert allocation.cpu_share.tolist() == [2.0, 0.0, 1.0, 0.0]
    assert evaluate(hand_cell(), allocation).total == pytest.approx(22 / 3, rel=1e-15)
    assert user_delays(hand_cell().as_batch(), allocation).max().tolist() == pytest.approx([3.0], rel=1e-15)
