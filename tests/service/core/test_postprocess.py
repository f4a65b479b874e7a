import math

import pytest
import torch
from torch import nn

from service.core.data import FAMILIES, paper_scenario, to_real_units
from service.core.model import LinkOutputs
from service.core.postprocess import (
    DECIDE_STAGES,
    FLOOR,
    NETWORK,
    ONE_HOT_PIPELINES,
    PIPELINES,
    allocate,
    decide,
    floor_allocation,
    link_scores,
    network_choice,
    soft_offload,
)
from service.core.problem import (
    LOCAL,
    Params,
    Scenario,
    collate,
    denormalise,
    evaluate,
    feasibility_violations,
    normalise,
)


def family_cells(seed: int, count: int = 1) -> list[Scenario]:
    generator = torch.Generator().manual_seed(seed)
    small = ("paper", "pathloss", "sparse", "hotspots", "hetero_cpu", "overload")
    return [FAMILIES[name](generator, num_servers=3) for name in small for _ in range(count)]


@pytest.mark.parametrize("pipeline", PIPELINES)
def test_every_pipeline_is_feasible_on_every_family(model, pipeline):
    scenarios = family_cells(1)
    batch = collate(scenarios)
    for floor in (False, True):
        allocation = allocate(model, batch, pipeline, floor)
        for index, scenario in enumerate(scenarios):
            assert feasibility_violations(scenario, allocation.scenario(batch, index)) == []


@pytest.mark.parametrize("pipeline", ONE_HOT_PIPELINES)
def test_association_pipelines_send_each_task_whole_and_silence_idle_links(model, pipeline):
    scenario = FAMILIES["pathloss"](torch.Generator().manual_seed(2), num_servers=4)
    batch = scenario.as_batch()
    allocation = allocate(model, batch, pipeline, floor=False).scenario(batch, 0)
    shares = torch.cat([allocation.offload, allocation.local_offload])
    assert bool(((shares == 0) | (shares == 1)).all())
    assert bool((allocation.power[allocation.offload == 0] == 0).all())
    assert bool((allocation.cpu_share[allocation.offload == 0] == 0).all())


def test_each_refinement_step_is_never_worse_than_the_one_before(model):
    scenarios = [paper_scenario(12, 4, torch.Generator().manual_seed(seed)) for seed in range(4)]
    batch = collate(scenarios)
    delays = {}
    for pipeline in ("associate", "improve", "power-control"):
        allocation = allocate(model, batch, pipeline, floor=False)
        delays[pipeline] = [evaluate(s, allocation.scenario(batch, i)).mean for i, s in enumerate(scenarios)]
    for before, after in zip(delays["associate"], delays["improve"], strict=True):
        assert after <= before * (1 + 1e-12)
    assert sum(delays["improve"]) < sum(delays["associate"])
    for before, after in zip(delays["improve"], delays["power-control"], strict=True):
        assert after <= before * (1 + 1e-12)


class Adversary(nn.Module):
    """A stand-in for a badly wrong network: it sends every user to the first server, at
    equal power, and never computes locally."""

    def __init__(self) -> None:
        super().__init__()
        self.unused = nn.Parameter(torch.zeros(()))

    def forward(self, batch) -> LinkOutputs:
        first = -10.0 * batch.link_server.to(batch.gain.dtype)
        return LinkOutputs(
            first,
            torch.zeros_like(first),
            torch.zeros_like(first),
            torch.full((batch.num_users,), -50.0, dtype=first.dtype),
        )


def near_far_cell() -> Scenario:
    """Two users and two servers in SI units, each user 60 dB louder at its own server than
    at the other: on one shared server the far user is drowned by the near one."""
    near, far = 1e-7, 1e-13
    params = Params(bandwidth=1e6, noise_power=1e-13, cycles_per_bit=100.0, p_max=0.2)
    return Scenario.from_dense([1e6, 2e6], [1e10, 1e10], [[near, far], [far, near]], params)


def test_the_floor_catches_a_network_that_starves_a_user():
    cell = near_far_cell()
    batch = cell.as_batch()
    wrong = Adversary()
    alone = evaluate(cell, allocate(wrong, batch, "associate", floor=False).scenario(batch, 0))
    assert alone.max > 1e6  # the network alone starves: megaseconds for a 2 Mbit task
    decision = decide(wrong, batch, "associate")
    answer = evaluate(cell, decision.allocation.scenario(batch, 0))
    assert decision.source == [FLOOR]
    assert feasibility_violations(cell, decision.allocation.scenario(batch, 0)) == []
    assert answer.max < 1.0  # each user on its near server: milliseconds
    assert all(math.isfinite(d) for d in answer.per_user.tolist())


def test_the_default_answer_is_never_worse_than_the_floor(model):
    scenarios = family_cells(3, count=2)
    batch = collate(scenarios)
    canonical, scale = normalise(batch)
    floor = denormalise(floor_allocation(canonical), scale)
    decision = decide(model, batch)
    for index, scenario in enumerate(scenarios):
        ours = evaluate(scenario, decision.allocation.scenario(batch, index)).mean
        theirs = evaluate(scenario, floor.scenario(batch, index)).mean
        assert decision.source[index] in (NETWORK, FLOOR)
        assert math.isfinite(ours) and ours <= theirs * (1 + 1e-12)


def test_a_fast_local_cpu_is_chosen_through_the_local_option(model):
    # One server far away and slow, a device CPU as fast as the server: local wins outright.
    params = Params(bandwidth=1e5, noise_power=1e-13, cycles_per_bit=100.0, p_max=0.1)
    cell = Scenario.from_dense([1e6], [1e9], [[1e-15]], params, local_cpu=[1e9])
    allocation = allocate(model, cell.as_batch()).scenario(cell.as_batch(), 0)
    assert float(allocation.local_offload[0]) == 1.0
    assert feasibility_violations(cell, allocation) == []


def test_the_local_option_joins_each_users_softmax(model):
    cell = Scenario.from_dense([1.0, 1.0], [1.0], [[0.5], [0.5]], local_cpu=[0.3, 0.0])
    canonical, _ = normalise(cell.as_batch())
    with torch.no_grad():
        scores = link_scores(model, canonical)
    offload, local = soft_offload(canonical, scores)
    totals = torch.zeros(2, dtype=torch.float64).index_add_(0, canonical.link_user, offload) + local
    assert torch.allclose(totals, torch.ones(2, dtype=torch.float64))
    assert float(local[1]) == 0.0  # no device CPU, no local share
    forced = LinkOutputs(scores.offload, scores.power, scores.cpu, torch.tensor([50.0, 50.0], dtype=torch.float64))
    assert network_choice(canonical, forced).tolist()[0] == LOCAL


@pytest.mark.parametrize("users, servers", [(1, 1), (1, 7), (7, 1), (300, 60)])
def test_sizes_from_one_by_one_to_three_hundred_by_sixty(model, users, servers):
    scenario = paper_scenario(users, servers, torch.Generator().manual_seed(users * 1000 + servers))
    allocation = allocate(model, scenario.as_batch()).scenario(scenario.as_batch(), 0)
    assert feasibility_violations(scenario, allocation) == []


def test_real_units_give_the_same_proportions_and_proportional_delays(model):
    generator = torch.Generator().manual_seed(3)
    paper = paper_scenario(9, 3, generator)
    real = to_real_units(paper, generator)
    for pipeline in ("associate", "kkt", "improve"):
        ours = allocate(model, paper.as_batch(), pipeline).scenario(paper.as_batch(), 0)
        theirs = allocate(model, real.as_batch(), pipeline).scenario(real.as_batch(), 0)
        assert torch.allclose(theirs.offload, ours.offload, atol=1e-9)
        assert torch.allclose(theirs.power / real.params.p_max, ours.power, rtol=1e-6, atol=1e-30)
        cpu_unit = real.params.cycles_per_bit * real.params.bandwidth
        assert torch.allclose(theirs.cpu_share / cpu_unit, ours.cpu_share, rtol=1e-6)
        ratio = float(real.task_size[0] / paper.task_size[0]) / real.params.bandwidth
        assert evaluate(real, theirs).mean == pytest.approx(evaluate(paper, ours).mean * ratio, rel=1e-5)


def test_permuting_users_and_servers_permutes_the_default_allocation(model):
    generator = torch.Generator().manual_seed(6)
    scenario = FAMILIES["sparse"](generator, num_servers=4)
    users, servers = torch.randperm(scenario.num_users, generator=generator), torch.randperm(4, generator=generator)
    gain = scenario.dense_gain()
    permuted = Scenario.from_dense(
        scenario.task_size[users],
        scenario.cpu[servers],
        gain[users][:, servers],
        scenario.params,
        scenario.local_cpu[users],
    )
    base = allocate(model, scenario.as_batch()).scenario(scenario.as_batch(), 0)
    moved = allocate(model, permuted.as_batch()).scenario(permuted.as_batch(), 0)
    dense = torch.zeros_like(gain)
    dense[scenario.link_user, scenario.link_server] = base.offload
    moved_dense = torch.zeros_like(gain)
    moved_dense[permuted.link_user, permuted.link_server] = moved.offload
    assert torch.equal(moved_dense, dense[users][:, servers])
    assert torch.equal(moved.local_offload, base.local_offload[users])


def test_a_batched_allocation_equals_single_allocations(model):
    scenarios = family_cells(7)
    batch = collate(scenarios)
    together = decide(model, batch)
    for index, scenario in enumerate(scenarios):
        alone = decide(model, scenario.as_batch())
        mixed = together.allocation.scenario(batch, index)
        single = alone.allocation.scenario(scenario.as_batch(), 0)
        assert torch.equal(mixed.offload, single.offload)
        assert torch.equal(mixed.local_offload, single.local_offload)
        assert torch.allclose(mixed.power, single.power, rtol=1e-5, atol=1e-30)
        assert torch.allclose(mixed.cpu_share, single.cpu_share, rtol=1e-9)
        assert together.source[index] == alone.source[0]


@pytest.mark.parametrize("pipeline", ["paper", "improve"])
def test_an_observed_decision_names_each_stage_once_and_answers_the_same(model, pipeline):
    batch = collate(family_cells(3))
    stages: list[str] = []
    observed = decide(model, batch, pipeline, stage_done=stages.append)
    plain = decide(model, batch, pipeline)
    assert stages == list(DECIDE_STAGES)
    for name in ("offload", "power", "cpu_share", "local_offload"):
        assert torch.equal(getattr(observed.allocation, name), getattr(plain.allocation, name))
    assert observed.source == plain.source


def test_rounds_for_is_the_torch_formula():
    # rounds_for runs in numpy; the same float64 operations as the torch formula it replaced.
    from types import SimpleNamespace

    from service.core.postprocess import MAX_ROUNDS, MOVE_ROUNDS, ROUND_USERS, rounds_for

    counts = torch.tensor([0, 1, 5, 89, 90, 91, 179, 180, 181, 359, 360, 361, 4000, 10**6])
    offsets = torch.cat([torch.zeros(1, dtype=torch.int64), torch.cumsum(counts, 0)])
    users = counts.to(torch.float64)
    for base in (1, 3, MOVE_ROUNDS):
        expected = torch.ceil(base * torch.clamp(users / ROUND_USERS, min=1.0)).to(torch.int64).clamp(max=MAX_ROUNDS)
        got = rounds_for(SimpleNamespace(user_offsets=offsets), base)
        assert got.dtype == torch.int64 and torch.equal(got, expected)
