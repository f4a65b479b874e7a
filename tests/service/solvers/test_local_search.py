import itertools
import math

import pytest
import torch

from service.bench.solvers import benchmark_local_search
from service.core.problem import (
    Allocation,
    Batch,
    Params,
    Scenario,
    evaluate,
    feasibility_violations,
    kkt_cpu_split,
    user_delays,
)
from service.solvers import SolverContext, get_solver
from service.solvers.local_search import local_search, multi_start

SNR_LOG2 = math.log2(1 + 1e9)  # rate of a lone user with h = 1, p = 1, sigma2 = 1e-9


def random_scenario(users: int, servers: int, seed: int) -> Scenario:
    generator = torch.Generator().manual_seed(seed)
    return Scenario(
        torch.rand(users, generator=generator, dtype=torch.float64) + 0.05,
        torch.rand(servers, generator=generator, dtype=torch.float64) + 0.05,
        torch.rand(users, servers, generator=generator, dtype=torch.float64),
    )


def group_optimum(scenario: Scenario, server: int, group: tuple[int, ...]) -> float:
    """Least total delay of ``group`` alone on ``server``: scaling every power up raises
    every SINR, so some member sends at p_max; the others' powers are searched on a
    log grid p_max * 10^(-6..0) (2001 levels for one, 161 x 161 for two), the CPU is split by
    KKT and everything is scored by problem.user_delays."""
    cell = Scenario(
        scenario.task_size[list(group)],
        scenario.cpu[[server]],
        scenario.gain[list(group)][:, [server]],
        scenario.params,
    )
    size = len(group)
    if size == 1:
        powers = torch.ones(1, 1, dtype=torch.float64)
    else:
        levels = torch.logspace(-6, 0, 2001 if size == 2 else 161, dtype=torch.float64)
        others = torch.cartesian_prod(*[levels] * (size - 1)).reshape(-1, size - 1)
        ones = torch.ones(others.shape[0], 1, dtype=torch.float64)
        powers = torch.cat([torch.cat([others[:, :k], ones, others[:, k:]], -1) for k in range(size)])
    powers = powers * scenario.params.p_max
    one = cell.as_batch()
    batch = Batch(
        *(
            getattr(one, name).expand(powers.shape[0], *getattr(one, name).shape[1:])
            for name in Batch.__dataclass_fields__
        )
    )
    offload = torch.ones(powers.shape[0], size, 1, dtype=torch.float64)
    allocation = Allocation(offload, powers.unsqueeze(-1), kkt_cpu_split(batch, offload))
    return float(user_delays(batch, allocation).total().min())


def exhaustive_optimum(scenario: Scenario) -> float:
    """Least mean delay over every association (servers decouple once it is fixed)."""
    users, servers = scenario.num_users, scenario.num_servers
    best = math.inf
    for association in itertools.product(range(servers), repeat=users):
        if not all(scenario.gain[i, j] > 0 for i, j in enumerate(association)):
            continue
        groups = [tuple(i for i in range(users) if association[i] == j) for j in range(servers)]
        total = sum(group_optimum(scenario, j, group) for j, group in enumerate(groups) if group)
        best = min(best, total / users)
    return best


def test_lone_user_takes_the_whole_server():
    # x = 1, p = p_max, f = f_1: D = 2 / log2(1 + 1e9) + 2 / 0.5.
    scenario = Scenario.from_dense([2.0], [0.5], [[1.0]])
    allocation = local_search(scenario, time_budget_s=None)
    assert feasibility_violations(scenario, allocation) == []
    assert allocation.offload.tolist() == [[1.0]]
    assert allocation.power.tolist() == [[1.0]]
    assert allocation.cpu_share.tolist() == [[0.5]]
    assert evaluate(scenario, allocation).mean == pytest.approx(2 / SNR_LOG2 + 4, rel=1e-12)


def test_two_equal_users_take_one_server_each():
    # Sharing a server costs computing (1 + 1)^2 / 1 = 4 in total, apart it is 1 + 1: they split,
    # each at full power with the whole CPU, D_i = 1 / log2(1 + 1e9) + 1.
    scenario = Scenario.from_dense([1.0, 1.0], [1.0, 1.0], [[1.0, 1.0], [1.0, 1.0]])
    allocation = local_search(scenario, time_budget_s=None)
    assert feasibility_violations(scenario, allocation) == []
    assert sorted(allocation.offload.argmax(-1).tolist()) == [0, 1]
    assert allocation.power.sum(-1).tolist() == [1.0, 1.0]
    assert evaluate(scenario, allocation).mean == pytest.approx(1 / SNR_LOG2 + 1, rel=1e-12)


@pytest.mark.parametrize("users, seed", [(2, 0), (2, 1), (3, 2), (3, 3), (3, 4), (3, 5)])
def test_finds_the_exhaustive_optimum_on_tiny_cells(users, seed):
    scenario = random_scenario(users, 2, seed)
    optimum = exhaustive_optimum(scenario)
    allocation = local_search(scenario, time_budget_s=None)
    assert feasibility_violations(scenario, allocation) == []
    # The grid's levels are 0.7% (one free power) or 9% (two) apart, so the search may beat
    # it by a little, never by more.
    assert evaluate(scenario, allocation).mean == pytest.approx(optimum, rel=2e-3)


def test_absent_links_stay_zero_in_real_units():
    params = Params(bandwidth=2e6, noise_power=1e-13, cycles_per_bit=500.0, p_max=0.2)
    links = [(0, 0, 3e-10), (1, 0, 1e-10), (1, 1, 2e-10), (2, 1, 5e-11), (3, 2, 1e-10), (3, 0, 1e-12)]
    scenario = Scenario.from_links([1e6, 3e6, 2e6, 5e5], [4e9, 1e9, 2e9], links, params)
    allocation = local_search(scenario, time_budget_s=None)
    assert feasibility_violations(scenario, allocation) == []
    absent = scenario.gain == 0
    for tensor in (allocation.offload, allocation.power, allocation.cpu_share):
        assert bool((tensor[absent] == 0).all())
    assert bool((allocation.power.sum(-1) <= params.p_max).all())


def test_same_seed_same_answer():
    scenario = random_scenario(12, 4, 7)
    first = local_search(scenario, time_budget_s=None, seed=3)
    second = local_search(scenario, time_budget_s=None, seed=3)
    for a, b in zip((first.offload, first.power, first.cpu_share), (second.offload, second.power, second.cpu_share)):
        assert torch.equal(a, b)


def test_never_worse_than_its_start_and_max_rounds_bounds_the_work():
    scenario = random_scenario(12, 4, 8)
    everyone_on_zero = torch.zeros(12, dtype=torch.long)
    untouched = local_search(scenario, time_budget_s=None, initial_association=everyone_on_zero, max_rounds=0)
    assert untouched.offload[:, 0].tolist() == [1.0] * 12
    searched = local_search(scenario, time_budget_s=None, initial_association=everyone_on_zero)
    assert evaluate(scenario, searched).mean < evaluate(scenario, untouched).mean
    assert feasibility_violations(scenario, searched) == []
    # No budget at all still gives the (power-controlled) start, feasible.
    assert feasibility_violations(scenario, local_search(scenario, time_budget_s=0.0)) == []


def test_rejects_a_start_on_an_absent_link():
    scenario = Scenario.from_dense([1.0, 1.0], [1.0, 1.0], [[1.0, 0.0], [1.0, 1.0]])
    with pytest.raises(ValueError):
        local_search(scenario, initial_association=torch.tensor([1, 0]))


def test_registered_as_a_solver():
    spec = get_solver("local-search")
    assert not spec.needs_model
    scenario = random_scenario(9, 3, 9)
    allocation = spec.solve(scenario, SolverContext(seed=0, time_budget_s=None))
    assert feasibility_violations(scenario, allocation) == []


def test_multi_start_is_never_worse_than_one_run():
    scenario = random_scenario(15, 5, 10)
    single = evaluate(scenario, local_search(scenario, time_budget_s=None)).mean
    assert evaluate(scenario, multi_start(scenario, restarts=3, time_budget_s=None)).mean <= single


def test_benchmark_rows_are_consistent():
    rows = benchmark_local_search(ms=(3,), ratios=(2,), instances=2, restarts=2)
    assert len(rows) == 1
    row = rows[0]
    assert (row["servers"], row["users"], row["instances"]) == (3, 6, 2)
    assert row["ratio"] == pytest.approx(row["local_search_mean_delay"] / row["multi_start_mean_delay"])
    assert 1.0 <= row["ratio"] <= row["worst_ratio"]


def test_real_units_give_the_same_association():
    # SPEC "Scale": the same cell in bits, cycles/s and 1e-10 gains has the same optimum.
    scenario = random_scenario(15, 5, 11)
    params = Params(bandwidth=1e6, noise_power=1e-9 * 1e-10 * 0.5, cycles_per_bit=100.0, p_max=0.5)
    real = Scenario(scenario.task_size * 1e6, scenario.cpu * 1e8, scenario.gain * 1e-10, params)
    normalised = local_search(scenario, time_budget_s=None)
    in_real_units = local_search(real, time_budget_s=None)
    assert torch.equal(normalised.offload, in_real_units.offload)
    assert torch.allclose(in_real_units.power, normalised.power * 0.5, rtol=1e-9)
    assert feasibility_violations(real, in_real_units) == []
