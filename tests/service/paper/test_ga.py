import math
import time

import torch

from service.core.problem import Params, Scenario, collate, evaluate, feasibility_violations
from service.paper.ga import GAConfig, decode, ga_allocation, run_ga
from service.solvers import SolverContext, get_solver

SMALL = GAConfig(population=20, generations=15)


def random_scenario(users: int, servers: int, seed: int) -> Scenario:
    generator = torch.Generator().manual_seed(seed)
    return Scenario(
        torch.rand(users, generator=generator, dtype=torch.float64) + 0.05,
        torch.rand(servers, generator=generator, dtype=torch.float64) + 0.05,
        torch.rand(users, servers, generator=generator, dtype=torch.float64),
    )


def test_single_link_gets_everything():
    # One user, one server: whatever the genes, x = 1, p = p_max, f = f_1.
    scenario = Scenario.from_dense([2.0], [0.5], [[1.0]])
    allocation = ga_allocation(scenario, SMALL)
    assert feasibility_violations(scenario, allocation) == []
    assert allocation.offload.tolist() == [[1.0]]
    assert allocation.power.tolist() == [[1.0]]
    assert allocation.cpu_share.tolist() == [[0.5]]
    # D = d / log2(1 + h p / sigma2) + c d / f = 2 / log2(1 + 1e9) + 4
    assert math.isclose(evaluate(scenario, allocation).mean, 2 / math.log2(1 + 1e9) + 4, rel_tol=1e-12)


def test_disjoint_links_decode_to_dedicated_servers():
    # User 0 reaches only server 0 and user 1 only server 1: no interference, no sharing.
    scenario = Scenario.from_links([1.0, 3.0], [2.0, 1.0], [(0, 0, 0.5), (1, 1, 0.25)], Params(p_max=2.0))
    allocation = ga_allocation(scenario, SMALL, seed=3)
    assert feasibility_violations(scenario, allocation) == []
    assert allocation.offload.tolist() == [[1.0, 0.0], [0.0, 1.0]]
    assert allocation.power.tolist() == [[2.0, 0.0], [0.0, 2.0]]
    assert allocation.cpu_share.tolist() == [[2.0, 0.0], [0.0, 1.0]]
    expected = [1.0 / math.log2(1 + 0.5 * 2 / 1e-9) + 1.0 / 2.0, 3.0 / math.log2(1 + 0.25 * 2 / 1e-9) + 3.0]
    assert torch.allclose(evaluate(scenario, allocation).per_user, torch.tensor(expected, dtype=torch.float64))


def test_decoded_genes_are_feasible_for_any_genes():
    scenario = random_scenario(5, 3, seed=1)
    batch = scenario.as_batch()
    genes = torch.rand(1, 5, 3, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    genes[0, 2] = 0.0  # a user whose genes are all zero still gets a feasible allocation
    allocation = decode(batch, genes).scenario(batch, 0)
    assert feasibility_violations(scenario, allocation) == []


def test_improves_over_initial_population_and_never_regresses():
    scenario = random_scenario(6, 2, seed=2)
    result = run_ga(scenario.as_batch(), GAConfig(population=30, generations=40), seed=0)
    history = result.history[:, 0]
    assert history.shape == (41,)
    assert bool((history[1:] <= history[:-1]).all())
    assert float(history[-1]) < float(history[0])
    allocation = result.allocation.scenario(scenario.as_batch(), 0)
    assert math.isclose(evaluate(scenario, allocation).mean, float(result.best_delay[0]), rel_tol=1e-12)


def test_deterministic_per_seed():
    scenario = random_scenario(4, 3, seed=4)
    first, again, other = (ga_allocation(scenario, SMALL, seed=s) for s in (7, 7, 8))
    assert torch.equal(first.offload, again.offload) and torch.equal(first.power, again.power)
    assert not torch.equal(first.offload, other.offload)


def test_batched_run_handles_padded_scenarios():
    scenarios = [random_scenario(3, 2, seed=5), random_scenario(5, 4, seed=6)]
    batch = collate(scenarios)
    result = run_ga(batch, SMALL, seed=0)
    for index, scenario in enumerate(scenarios):
        allocation = result.allocation.scenario(batch, index)
        assert feasibility_violations(scenario, allocation) == []
        assert math.isclose(evaluate(scenario, allocation).mean, float(result.best_delay[index]), rel_tol=1e-12)


def test_registered_solver_respects_time_budget_and_is_feasible():
    scenario = random_scenario(6, 3, seed=8)
    started = time.perf_counter()
    allocation = get_solver("ga").solve(scenario, SolverContext(seed=1, time_budget_s=0.05))
    elapsed = time.perf_counter() - started
    assert feasibility_violations(scenario, allocation) == []
    # The budget is checked between generations; one generation of a 6x3 cell takes milliseconds,
    # while all 500 would take seconds.
    assert elapsed < 0.5


def test_a_time_budget_stops_the_generations_early():
    result = run_ga(random_scenario(6, 3, seed=8).as_batch(), GAConfig(), seed=1, time_budget_s=0.05)
    assert 1 < result.history.shape[0] < GAConfig().generations + 1
