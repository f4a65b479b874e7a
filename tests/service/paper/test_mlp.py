import math

import pytest
import torch

from service.core.model import LinkOutputs
from service.core.problem import Params, Scenario, collate, evaluate, feasibility_violations
from service.paper.mlp import AllocationMLP, MLPConfig, _blend, mlp_allocation, mlp_di_allocation, softmax_heads


def random_scenario(users: int, servers: int, seed: int, params: Params | None = None) -> Scenario:
    generator = torch.Generator().manual_seed(seed)
    return Scenario(
        torch.rand(users, generator=generator, dtype=torch.float64) + 0.05,
        torch.rand(servers, generator=generator, dtype=torch.float64) + 0.05,
        torch.rand(users, servers, generator=generator, dtype=torch.float64),
        params or Params(),
    )


def make_mlp(users: int, servers: int) -> AllocationMLP:
    torch.manual_seed(0)
    return AllocationMLP(MLPConfig(users, servers)).eval()


def test_four_layers_of_width_64():
    model = make_mlp(6, 2)
    linear = [m for m in model.modules() if isinstance(m, torch.nn.Linear)]
    assert [(layer.in_features, layer.out_features) for layer in linear] == [
        (6 + 2 + 12, 64),
        (64, 64),
        (64, 64),
        (64, 36),
    ]


def test_softmax_heads_by_hand():
    # Equal logits: x and p split equally over each user's two links, f over each server's two.
    scenario = Scenario.from_dense([1.0, 1.0], [0.4, 0.8], [[0.5, 0.5], [0.5, 0.5]], Params(p_max=2.0))
    zeros = torch.zeros(1, 2, 2)
    soft = softmax_heads(scenario.as_batch(), LinkOutputs(zeros, zeros, zeros))
    assert torch.allclose(soft.offload, torch.full((1, 2, 2), 0.5, dtype=torch.float64))
    assert torch.allclose(soft.power, torch.full((1, 2, 2), 1.0, dtype=torch.float64))
    assert torch.allclose(soft.cpu_share, torch.tensor([[[0.2, 0.4], [0.2, 0.4]]], dtype=torch.float64))


def test_trained_size_allocation_is_feasible_in_real_units():
    model = make_mlp(4, 2)
    real = Params(bandwidth=1e6, noise_power=1e-13, cycles_per_bit=100.0, p_max=0.5)
    scenario = random_scenario(4, 2, seed=1, params=real)
    scenario = Scenario(scenario.task_size * 1e5, scenario.cpu * 1e8, scenario.gain * 1e-10, real)
    allocation = mlp_allocation(model, scenario.as_batch()).scenario(scenario.as_batch(), 0)
    assert feasibility_violations(scenario, allocation) == []


def test_wrong_size_is_refused():
    with pytest.raises(ValueError, match="4 users x 2 servers"):
        mlp_allocation(make_mlp(4, 2), random_scenario(6, 2, seed=0).as_batch())


def test_distribution_free_equals_trained_size_on_its_own_size():
    model = make_mlp(4, 2)
    batch = random_scenario(4, 2, seed=2).as_batch()
    direct, free = mlp_allocation(model, batch), mlp_di_allocation(model, batch, seed=5)
    for a, b in zip((direct.offload, direct.power, direct.cpu_share), (free.offload, free.power, free.cpu_share)):
        assert torch.allclose(a, b, rtol=1e-12, atol=0)


@pytest.mark.parametrize("users, servers", [(9, 3), (30, 10), (2, 1)])
def test_distribution_free_handles_other_sizes(users, servers):
    model = make_mlp(4, 2)
    scenarios = [random_scenario(users, servers, seed=s) for s in range(3)]
    batch = collate(scenarios)
    allocation = mlp_di_allocation(model, batch, seed=1)
    for index, scenario in enumerate(scenarios):
        cell = allocation.scenario(batch, index)
        assert feasibility_violations(scenario, cell) == []
        assert math.isfinite(evaluate(scenario, cell).mean)


def test_distribution_free_is_seeded():
    model = make_mlp(4, 2)
    batch = random_scenario(8, 4, seed=3).as_batch()
    first, again, other = (mlp_di_allocation(model, batch, seed=s) for s in (1, 1, 2))
    assert torch.equal(first.offload, again.offload)
    assert not torch.equal(first.offload, other.offload)


def test_blend_by_hand():
    # One row of four present links, the first one seen: it gets 1/4 of the row, the three
    # unseen links share 3/4 in proportion to their noise 1 : 1 : 2.
    model_share = torch.tensor([[1.0, 0.0, 0.0, 0.0]])
    noise = torch.tensor([[9.0, 1.0, 1.0, 2.0]])
    seen = torch.tensor([[True, False, False, False]])
    present = torch.ones(1, 4, dtype=torch.bool)
    blended = _blend(model_share, noise, seen, present, dim=-1)
    assert torch.allclose(blended, torch.tensor([[0.25, 0.1875, 0.1875, 0.375]]))
