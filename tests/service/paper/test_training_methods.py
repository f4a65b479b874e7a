import math

import pytest
import torch

from service.core.model import LOGNN, LOGNNConfig
from service.core.problem import Scenario, collate
from service.paper.ga import GAConfig
from service.paper.mlp import AllocationMLP, MLPConfig
from service.paper.training_methods import METHODS, MethodConfig, ga_labels, lognn_policy, mlp_policy, train, train_mlp

TINY = MethodConfig(epochs=2, batch_size=4, label_ga=GAConfig(population=8, generations=3))


def cells(count: int, seed: int, users: int = 4, servers: int = 2) -> list[Scenario]:
    generator = torch.Generator().manual_seed(seed)
    return [
        Scenario(
            torch.rand(users, generator=generator, dtype=torch.float64) + 0.05,
            torch.rand(servers, generator=generator, dtype=torch.float64) + 0.05,
            torch.rand(users, servers, generator=generator, dtype=torch.float64),
        )
        for _ in range(count)
    ]


def make_policy(network: str):
    torch.manual_seed(0)
    if network == "LOGNN":
        return lognn_policy(LOGNN(LOGNNConfig(hidden=16)))
    return mlp_policy(AllocationMLP(MLPConfig(4, 2)))


@pytest.mark.parametrize("network", ["LOGNN", "MLP"])
@pytest.mark.parametrize("method", METHODS)
def test_every_method_runs_with_finite_losses(network, method):
    run = train(make_policy(network), method, cells(8, seed=1), cells(4, seed=2), TINY)
    assert [record.epoch for record in run.epochs] == [0, 1, 2]
    for record in run.epochs[1:]:
        assert math.isfinite(record.loss)
        assert record.seconds > 0
    for record in run.epochs:
        assert math.isfinite(record.train_delay) and math.isfinite(record.test_delay)
    assert (run.label_seconds > 0) == (method == "supervised")


def test_unsupervised_training_lowers_the_objective():
    policy = make_policy("LOGNN")
    run = train(
        policy,
        "unsupervised",
        cells(8, seed=3),
        cells(4, seed=4),
        MethodConfig(epochs=6, batch_size=4, learning_rate=1e-2),
    )
    assert run.epochs[-1].train_delay < run.epochs[0].train_delay
    assert run.epochs[-1].loss < run.epochs[1].loss


def test_ga_labels_are_proportions():
    batch = collate(cells(3, seed=5))
    labels = ga_labels(batch, GAConfig(population=8, generations=3), seed=0)
    assert torch.allclose(labels.offload.sum(-1), torch.ones(3, 4, dtype=torch.float64))
    assert bool((labels.power.sum(-1) <= 1 + 1e-12).all())
    assert bool((labels.cpu_share.sum(-2) <= 1 + 1e-12).all())


def test_unknown_method_is_refused():
    with pytest.raises(ValueError, match="unknown training method"):
        train(make_policy("MLP"), "evolution", cells(4, seed=6), (), TINY)


def test_train_mlp_records_only_timing_and_loss():
    model, run = train_mlp(4, 2, cells(8, seed=7), TINY)
    assert model.config == MLPConfig(4, 2)
    assert run.training_seconds > 0
    assert all(math.isnan(record.train_delay) for record in run.epochs)
    assert not model.training
