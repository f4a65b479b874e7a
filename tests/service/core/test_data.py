import torch

from service.core.data import PaperDistribution, held_out_set, paper_instances, paper_scenario, to_real_units
from service.core.problem import Params, normalise


def test_paper_scenario_follows_the_paper_distribution():
    scenario = paper_scenario(300, 100, torch.Generator().manual_seed(0))
    assert scenario.params == Params()
    for values in (scenario.task_size, scenario.cpu, scenario.gain):
        assert bool(((values > 0) & (values <= 1)).all())
    assert abs(float(scenario.gain.mean()) - 0.5) < 0.01


def test_a_seed_fixes_the_data():
    first = paper_instances(6, 2, 3, seed=11)
    second = paper_instances(6, 2, 3, seed=11)
    assert all(torch.equal(a.gain, b.gain) and torch.equal(a.task_size, b.task_size) for a, b in zip(first, second))
    assert not torch.equal(first[0].gain, paper_instances(6, 2, 1, seed=12)[0].gain)


def test_held_out_set_is_fixed_and_mixes_sizes():
    first, second = held_out_set(12), held_out_set(12)
    assert [s.gain.shape for s in first] == [s.gain.shape for s in second]
    assert all(torch.equal(a.gain, b.gain) for a, b in zip(first, second))
    assert len({s.gain.shape for s in first}) > 3


def test_sparse_cells_keep_every_users_strongest_link():
    scenario = paper_scenario(40, 10, torch.Generator().manual_seed(1), link_density=0.2)
    present = scenario.gain > 0
    assert bool(present.any(-1).all())
    assert float(present.double().mean()) < 0.5


def test_distribution_sizes_stay_in_range_and_real_units_normalise_back():
    distribution = PaperDistribution(
        min_servers=3, max_servers=5, min_ratio=2, max_ratio=4, group_size=4, real_units_fraction=1.0
    )
    generator = torch.Generator().manual_seed(2)
    for _ in range(10):
        group = distribution(generator)
        users, servers = group[0].gain.shape
        assert 3 <= servers <= 5 and 2 * servers <= users <= 4 * servers
        assert len(group) == 4 and all(s.gain.shape == (users, servers) for s in group)
        for scenario in group:
            canonical, _ = normalise(scenario.as_batch())
            assert float(scenario.params.noise_power) < 1e-12
            assert float(canonical.gain.max()) <= 1.0 + 1e-9
            assert float(canonical.cpu.max()) <= 1.0 + 1e-9


def test_equal_links_groups_shrink_for_large_cells():
    distribution = PaperDistribution(group_size=32, equal_links=True)
    assert distribution.group_count(30, 10) == 32
    assert distribution.group_count(140, 35) < 4
    assert distribution.group_count(4, 2) == 128


def test_real_units_change_only_the_units():
    generator = torch.Generator().manual_seed(3)
    paper = paper_scenario(5, 2, generator)
    real = to_real_units(paper, generator)
    ratio = real.task_size / paper.task_size
    assert torch.allclose(ratio, ratio[0].expand_as(ratio))
    assert 1e4 <= float(ratio[0]) <= 1e7
