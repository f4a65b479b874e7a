"""The compiled exact check against the tensor check it stands in for, bit for bit."""

import random

import pytest
import torch

from service.core.data import FAMILIES, to_real_units
from service.core.problem import Allocation, Scenario, allocation_from_choice, fallback_choice, make_feasible
from service.core.problem.compiled_check import passing_delays
from service.core.problem.feasibility import checked_report, tensor_checked_report
from tests.service.core.problem.cells import random_batch, random_shares


def family_cells(seed: int) -> list[Scenario]:
    """Two small cells of every family (4 servers where it allows), one with local CPUs, and one in real units."""
    generator = torch.Generator().manual_seed(seed)
    cells = []
    for family in FAMILIES.values():
        servers = min(max(family.sizes.min_servers, 4), family.sizes.max_servers)
        cells.append(family(generator, num_servers=servers))
        cells.append(family.with_local_fraction(0.5)(generator, num_servers=servers))
    cells.append(to_real_units(cells[0], generator))  # real units: bits, Hz, watts, cycles per second
    return cells


def answers(scenario: Scenario, rng: random.Random) -> list[Allocation]:
    """A one-hot answer (the fallback's: local where the device has a CPU) and a fractional one."""
    batch = scenario.as_batch()
    one_hot = allocation_from_choice(batch, fallback_choice(batch))
    offload = random_shares(rng, scenario.num_links)
    local = random_shares(rng, scenario.num_users) * (scenario.local_cpu > 0)
    power = random_shares(rng, scenario.num_links) * scenario.params.p_max
    fractional = make_feasible(batch, offload, local, power)
    return [one_hot, fractional]


def assert_same(scenario: Scenario, allocation: Allocation) -> None:
    fast = passing_delays(scenario, allocation, 1e-9)
    report, problems = tensor_checked_report(scenario, allocation)
    assert problems == []
    assert fast is not None
    assert torch.equal(fast[0], report.transmission)
    assert torch.equal(fast[1], report.computing)
    checked, none = checked_report(scenario, allocation)
    assert none == [] and checked is not None
    assert torch.equal(checked.transmission, report.transmission) and torch.equal(checked.computing, report.computing)


@pytest.mark.parametrize("seed", [0, 1])
def test_the_compiled_check_gives_the_tensor_checks_delays_on_every_family(seed):
    rng = random.Random(seed)
    for scenario in family_cells(seed):
        for allocation in answers(scenario, rng):
            assert_same(scenario, allocation)


@pytest.mark.parametrize("seed", range(4))
def test_the_compiled_check_on_small_random_cells_with_unlinked_and_cpuless_users(seed):
    # density 0.4: users without links (served locally); local_share 0.5: devices without CPUs.
    batch = random_batch(seed, 12, max_users=6, max_servers=4, density=0.4, local_share=0.5)
    rng = random.Random(seed)
    for index in range(batch.num_scenarios):
        scenario = batch.scenario(index)
        for allocation in answers(scenario, rng):
            assert_same(scenario, allocation)


def test_a_user_without_links_and_one_without_a_local_cpu():
    scenario = Scenario.from_links([1.0, 2.0, 0.5], [3.0], [1, 2], [0, 0], [0.5, 2.0], local_cpu=[1.5, 0.0, 2.0])
    allocation = Allocation(
        torch.tensor([1.0, 0.25], dtype=torch.float64),
        torch.tensor([0.3, 1.0], dtype=torch.float64),
        torch.tensor([2.0, 1.0], dtype=torch.float64),
        torch.tensor([1.0, 0.0, 0.75], dtype=torch.float64),
    )
    assert_same(scenario, allocation)


@pytest.mark.parametrize(
    "field, index, value",
    [
        ("offload", 0, 0.9),  # shares no longer sum to 1
        ("power", 0, 5.0),  # above p_max
        ("cpu_share", 0, 10.0),  # above the server's capacity
        ("power", 1, float("nan")),
        ("cpu_share", 1, -1.0),
        ("local_offload", 1, 0.5),  # a share on a device without a CPU (and a sum above 1)
        ("cpu_share", 0, 0.0),  # a carrying link without CPU: infinite delay
    ],
)
def test_an_answer_that_breaks_something_is_left_to_the_tensor_check(field, index, value):
    scenario = Scenario.from_links([1.0, 2.0, 0.5], [3.0], [1, 2], [0, 0], [0.5, 2.0], local_cpu=[1.5, 0.0, 2.0])
    values = {
        "offload": torch.tensor([1.0, 0.25], dtype=torch.float64),
        "power": torch.tensor([0.3, 1.0], dtype=torch.float64),
        "cpu_share": torch.tensor([2.0, 1.0], dtype=torch.float64),
        "local_offload": torch.tensor([1.0, 0.0, 0.75], dtype=torch.float64),
    }
    values[field][index] = value
    allocation = Allocation(**values)
    assert passing_delays(scenario, allocation, 1e-9) is None
    report, problems = checked_report(scenario, allocation)
    expected_report, expected = tensor_checked_report(scenario, allocation)
    assert problems == expected and problems
    assert report is not None
    assert torch.equal(report.per_user, expected_report.per_user) or not bool(torch.isfinite(report.per_user).all())


def test_extreme_units_keep_the_bits():
    # Values whose products leave float64 unless mantissas and exponents are kept apart.
    scenario = Scenario.from_links(
        [1e-200, 3e150],
        [1e-150, 2e200],
        [0, 1, 1],
        [0, 0, 1],
        [1e-250, 1e100, 5e-200],
        local_cpu=[0.0, 1e-100],
    )
    allocation = Allocation(
        torch.tensor([1.0, 0.5, 0.25], dtype=torch.float64),
        torch.tensor([1e-300, 0.5, 0.5], dtype=torch.float64),
        torch.tensor([1e-150, 0.0, 2e200], dtype=torch.float64),
        torch.tensor([0.0, 0.25], dtype=torch.float64),
    )
    bad = dict(vars(allocation))
    bad["cpu_share"] = torch.tensor([1e-150, 1e-160, 2e200], dtype=torch.float64)
    allocation = Allocation(**bad)
    fast = passing_delays(scenario, allocation, 1e-9)
    report, problems = tensor_checked_report(scenario, allocation)
    if problems:
        assert fast is None
    else:
        assert fast is not None and torch.equal(fast[0], report.transmission) and torch.equal(fast[1], report.computing)


def test_the_scaled_helpers_give_scaleds_bits_across_float64s_range():
    # Plain arithmetic where every intermediate is normal, mantissas and exponents elsewhere:
    # both must be objective.scaled's bits, subnormal and overflowing results included.
    from service.core.problem.compiled_check import _scaled, _scaled_cpu, _scaled_one
    from service.core.problem.compiled_units import _divided_twice, _times_once, _times_twice
    from service.core.problem.objective import scaled

    generator = torch.Generator().manual_seed(3)
    size = 4000
    exponents = torch.randint(-330, 330, (5, size), generator=generator).to(torch.float64)
    values = torch.rand(5, size, generator=generator, dtype=torch.float64) * 10.0**exponents
    values[0, ::9] = 0.0
    v, a, b, c, d = values
    helpers = [
        (_scaled, (v, a, b, c, d), scaled(v, (a, b), (c, d))),
        (_scaled_one, (v, a, b), scaled(v, (a,), (b,))),
        (_scaled_cpu, (v, a, b, c), scaled(v, (a, b), (c,))),
        (_divided_twice, (v, a, b), scaled(v, (), (a, b))),
        (_scaled_one, (v, a, b), scaled(v, (a,), (b,))),
        (_times_once, (v, a), scaled(v, (a,))),
        (_times_twice, (v, a, b), scaled(v, (a, b))),
    ]
    for helper, operands, expected in helpers:
        got = torch.tensor([helper(*(float(x[i]) for x in operands)) for i in range(size)], dtype=torch.float64)
        nan = expected.isnan()  # 0 x inf, inf / inf: NaN in both
        assert torch.equal(got.isnan(), nan) and torch.equal(got[~nan], expected[~nan]), helper
