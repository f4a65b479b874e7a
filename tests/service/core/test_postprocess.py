import pytest
import torch

from service.core.data import paper_scenario, to_real_units
from service.core.model import LOGNN, LOGNNConfig
from service.core.postprocess import PIPELINES, allocate, link_scores, network_association
from service.core.problem import Scenario, collate, evaluate, feasibility_violations, normalise


@pytest.mark.parametrize("pipeline", PIPELINES)
def test_every_pipeline_is_feasible_and_leaves_absent_links_at_exactly_zero(model, pipeline):
    generator = torch.Generator().manual_seed(1)
    scenarios = [paper_scenario(8, 3, generator, link_density=0.5), paper_scenario(3, 5, generator, link_density=0.4)]
    batch = collate(scenarios)
    allocation = allocate(model, batch, pipeline)
    for index, scenario in enumerate(scenarios):
        single = allocation.scenario(batch, index)
        assert feasibility_violations(scenario, single) == []
        absent = scenario.gain == 0
        for tensor in (single.offload, single.power, single.cpu_share):
            assert bool((tensor[absent] == 0).all())
    padded = ~batch.link_mask
    for tensor in (allocation.offload, allocation.power, allocation.cpu_share):
        assert bool((tensor[padded] == 0).all())


@pytest.mark.parametrize("pipeline", ["associate", "full-power", "improve", "power-control"])
def test_association_pipelines_send_each_task_whole_and_silence_idle_links(model, pipeline):
    scenario = paper_scenario(10, 4, torch.Generator().manual_seed(2))
    batch = scenario.as_batch()
    allocation = allocate(model, batch, pipeline).scenario(batch, 0)
    assert bool(((allocation.offload == 0) | (allocation.offload == 1)).all())
    assert bool((allocation.power[allocation.offload == 0] == 0).all())
    assert bool((allocation.cpu_share[allocation.offload == 0] == 0).all())
    if pipeline in ("associate", "full-power"):
        canonical, _ = normalise(batch)
        with torch.no_grad():
            chosen = network_association(canonical, link_scores(model, canonical))[0]
        assert torch.equal(allocation.offload.argmax(-1), chosen)


def test_each_refinement_step_is_never_worse_than_the_one_before(model):
    generator = torch.Generator().manual_seed(5)
    scenarios = [paper_scenario(12, 4, generator) for _ in range(4)]
    batch = collate(scenarios)
    delays = {}
    for pipeline in ("associate", "improve", "power-control"):
        allocation = allocate(model, batch, pipeline)
        delays[pipeline] = [evaluate(s, allocation.scenario(batch, i)).mean for i, s in enumerate(scenarios)]
    for before, after in zip(delays["associate"], delays["improve"]):
        assert after <= before * (1 + 1e-12)
    assert sum(delays["improve"]) < sum(delays["associate"])
    for before, after in zip(delays["improve"], delays["power-control"]):
        assert after <= before * (1 + 1e-12)


@pytest.mark.parametrize("users, servers", [(1, 1), (1, 7), (7, 1), (500, 100)])
def test_sizes_from_one_by_one_to_five_hundred_by_one_hundred(users, servers):
    small = LOGNN(LOGNNConfig(hidden=16)).eval()
    scenario = paper_scenario(users, servers, torch.Generator().manual_seed(users * 1000 + servers))
    allocation = allocate(small, scenario.as_batch()).scenario(scenario.as_batch(), 0)
    assert feasibility_violations(scenario, allocation) == []


def test_real_units_give_the_same_proportions_and_proportional_delays(model):
    generator = torch.Generator().manual_seed(3)
    paper = paper_scenario(9, 3, generator)
    real = to_real_units(paper, generator)
    for pipeline in ("associate", "kkt"):
        ours = allocate(model, paper.as_batch(), pipeline).scenario(paper.as_batch(), 0)
        theirs = allocate(model, real.as_batch(), pipeline).scenario(real.as_batch(), 0)
        assert torch.allclose(theirs.offload, ours.offload, atol=1e-9)
        assert torch.allclose(theirs.power / real.params.p_max, ours.power, rtol=1e-6, atol=1e-30)
        cpu_unit = real.params.cycles_per_bit * real.params.bandwidth
        assert torch.allclose(theirs.cpu_share / cpu_unit, ours.cpu_share, rtol=1e-6)
        ratio = float(real.task_size[0] / paper.task_size[0]) / real.params.bandwidth
        assert evaluate(real, theirs).mean == pytest.approx(evaluate(paper, ours).mean * ratio, rel=1e-5)


def test_sparse_and_dense_inputs_give_the_same_allocation(model):
    dense = paper_scenario(6, 3, torch.Generator().manual_seed(4), link_density=0.5)
    sparse = Scenario.from_links(dense.task_size, dense.cpu, dense.links(), dense.params)
    first = allocate(model, dense.as_batch())
    second = allocate(model, sparse.as_batch())
    assert torch.equal(first.offload, second.offload) and torch.equal(first.power, second.power)


def test_permuting_users_and_servers_permutes_the_default_allocation(model):
    generator = torch.Generator().manual_seed(6)
    scenario = paper_scenario(9, 4, generator, link_density=0.8)
    users, servers = torch.randperm(9, generator=generator), torch.randperm(4, generator=generator)
    permuted = Scenario(
        scenario.task_size[users], scenario.cpu[servers], scenario.gain[users][:, servers], scenario.params
    )
    base = allocate(model, scenario.as_batch()).scenario(scenario.as_batch(), 0)
    moved = allocate(model, permuted.as_batch()).scenario(permuted.as_batch(), 0)
    for original, shuffled in zip(
        (base.offload, base.power, base.cpu_share), (moved.offload, moved.power, moved.cpu_share)
    ):
        assert torch.allclose(shuffled, original[users][:, servers], rtol=1e-5, atol=1e-12)


def test_a_batched_allocation_equals_single_allocations(model):
    generator = torch.Generator().manual_seed(7)
    scenarios = [paper_scenario(10, 3, generator), paper_scenario(4, 4, generator, link_density=0.5)]
    batch = collate(scenarios)
    together = allocate(model, batch)
    for index, scenario in enumerate(scenarios):
        alone = allocate(model, scenario.as_batch()).scenario(scenario.as_batch(), 0)
        mixed = together.scenario(batch, index)
        assert torch.equal(mixed.offload, alone.offload)
        assert torch.allclose(mixed.power, alone.power, rtol=1e-5, atol=1e-12)
        assert torch.allclose(mixed.cpu_share, alone.cpu_share, rtol=1e-9)
