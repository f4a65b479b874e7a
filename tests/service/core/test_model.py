import io

import torch

from service.core.data import paper_scenario
from service.core.model import LOGNN, LOGNNConfig
from service.core.postprocess import link_scores
from service.core.problem import Scenario, collate, normalise


def scores_of(model: LOGNN, scenarios: list[Scenario]):
    canonical, _ = normalise(collate(scenarios))
    with torch.no_grad():
        return link_scores(model, canonical)


def test_permuting_users_or_servers_permutes_the_outputs(model):
    generator = torch.Generator().manual_seed(1)
    scenario = paper_scenario(7, 4, generator, link_density=0.7)
    users = torch.randperm(7, generator=generator)
    servers = torch.randperm(4, generator=generator)
    permuted = Scenario(
        scenario.task_size[users], scenario.cpu[servers], scenario.gain[users][:, servers], scenario.params
    )
    base = scores_of(model, [scenario])
    moved = scores_of(model, [permuted])
    for original, shuffled in zip(base, moved):
        expected = original[0][users][:, servers]
        mask = permuted.gain > 0
        assert torch.allclose(shuffled[0][mask], expected[mask], atol=1e-5)


def test_batched_forward_equals_single_forwards(model):
    generator = torch.Generator().manual_seed(2)
    scenarios = [
        paper_scenario(5, 2, generator),
        paper_scenario(9, 4, generator, link_density=0.5),
        paper_scenario(1, 1, generator),
    ]
    batched = scores_of(model, scenarios)
    for index, scenario in enumerate(scenarios):
        single = scores_of(model, [scenario])
        mask = scenario.gain > 0
        n, m = scenario.gain.shape
        for together, alone in zip(batched, single):
            assert torch.allclose(together[index, :n, :m][mask], alone[0][mask], atol=1e-5)


def test_checkpoint_round_trip_rebuilds_identical_outputs(model):
    buffer = io.BytesIO()
    torch.save({"config": model.config.to_dict(), "state_dict": model.state_dict()}, buffer)
    buffer.seek(0)
    checkpoint = torch.load(buffer, weights_only=True)
    rebuilt = LOGNN(LOGNNConfig.from_dict(checkpoint["config"]))
    rebuilt.load_state_dict(checkpoint["state_dict"])
    rebuilt.eval()
    scenario = paper_scenario(6, 3, torch.Generator().manual_seed(3))
    for first, second in zip(scores_of(model, [scenario]), scores_of(rebuilt, [scenario])):
        assert torch.equal(first, second)


def test_config_round_trip_ignores_unknown_keys():
    config = LOGNNConfig(hidden=16, layers=1)
    assert LOGNNConfig.from_dict({**config.to_dict(), "unknown": 1}) == config
