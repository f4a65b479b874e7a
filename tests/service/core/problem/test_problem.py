import math

import pytest
import torch

from service.core.data import paper_scenario, to_real_units
from service.core.problem import (
    Allocation,
    Params,
    Scenario,
    best_link,
    collate,
    computing_lower_bound,
    denormalise,
    evaluate,
    feasibility_violations,
    fill_server_power,
    kkt_cpu_split,
    make_feasible,
    normalise,
    one_hot_association,
    relaxed_user_delays,
    server_computing_delay,
    single_move_deltas,
    user_delays,
)


def hand_case() -> tuple[Scenario, Allocation]:
    """User 0 sends everything to server 0; user 1 splits half/half, so it interferes with
    user 0 at server 0. Noise 1 and p_max 2 keep every SINR a small round number."""
    scenario = Scenario.from_dense(
        [1.0, 2.0],
        [2.0, 1.0],
        [[3.0, 0.0], [1.0, 3.0]],
        Params(bandwidth=1.0, noise_power=1.0, cycles_per_bit=1.0, p_max=2.0),
    )
    allocation = Allocation(
        offload=torch.tensor([[1.0, 0.0], [0.5, 0.5]], dtype=torch.float64),
        power=torch.tensor([[1.0, 0.0], [1.0, 1.0]], dtype=torch.float64),
        cpu_share=torch.tensor([[1.0, 0.0], [1.0, 1.0]], dtype=torch.float64),
    )
    return scenario, allocation


def test_objective_on_a_two_by_two_case_computed_by_hand():
    scenario, allocation = hand_case()
    # Server 0 hears 3*1 from user 0 and 1*1 from user 1; server 1 hears only user 1 (3*1).
    rate_00 = math.log2(1 + 3 / (1 + 1))  # SINR 1.5
    rate_10 = math.log2(1 + 1 / (3 + 1))  # SINR 0.25
    rate_11 = math.log2(1 + 3 / 1)  # SINR 3, rate 2
    user0 = 1 * 1 / rate_00 + 1 * 1 / 1
    user1_transmission = 2 * 0.5 / rate_10 + 2 * 0.5 / rate_11
    user1_computing = 2 * 0.5 / 1 + 2 * 0.5 / 1
    report = evaluate(scenario, allocation)
    assert report.transmission.tolist() == pytest.approx([1 / rate_00, user1_transmission], rel=1e-12)
    assert report.computing.tolist() == pytest.approx([1.0, user1_computing], rel=1e-12)
    user1 = user1_transmission + user1_computing
    assert report.mean == pytest.approx((user0 + user1) / 2, rel=1e-12)
    assert report.total == pytest.approx(user0 + user1, rel=1e-12)
    assert report.max == pytest.approx(max(user0, user1), rel=1e-12)
    assert feasibility_violations(scenario, allocation) == []


def test_links_without_offload_contribute_nothing_even_without_power_or_cpu():
    scenario, allocation = hand_case()
    # Give user 0 a real link to server 1 (gain 1) that carries nothing, has no power and no CPU.
    scenario = Scenario.from_dense(scenario.task_size, scenario.cpu, [[3.0, 1.0], [1.0, 3.0]], scenario.params)
    before = evaluate(*hand_case())
    after = evaluate(scenario, allocation)
    assert torch.equal(before.per_user, after.per_user)


def test_offload_on_a_link_without_power_is_reported_infinite():
    scenario, allocation = hand_case()
    starved = Allocation(
        allocation.offload, torch.tensor([[1.0, 0.0], [1.0, 0.0]], dtype=torch.float64), allocation.cpu_share
    )
    report = evaluate(scenario, starved)
    assert math.isinf(report.per_user[1]) and not report.finite
    assert math.isfinite(report.per_user[0])
    assert any("infinite delay" in problem for problem in feasibility_violations(scenario, starved))


def test_kkt_split_beats_random_feasible_cpu_splits():
    generator = torch.Generator().manual_seed(3)
    scenario = paper_scenario(8, 3, generator)
    batch = scenario.as_batch()
    offload = torch.rand(1, 8, 3, generator=generator, dtype=torch.float64)
    offload = offload / offload.sum(-1, keepdim=True)
    power = torch.full_like(offload, 1.0 / 3)
    kkt = kkt_cpu_split(batch, offload)
    best = user_delays(batch, Allocation(offload, power, kkt)).computing.sum()
    assert float(best) == pytest.approx(float(server_computing_delay(batch, offload).sum()), rel=1e-12)
    for _ in range(50):
        noise = kkt * torch.exp(0.3 * torch.randn(kkt.shape, generator=generator, dtype=torch.float64))
        random_split = noise / noise.sum(-2, keepdim=True) * batch.cpu.unsqueeze(-2)
        other = user_delays(batch, Allocation(offload, power, random_split)).computing.sum()
        assert float(other) >= float(best)


def test_lower_bound_holds_for_an_allocation():
    generator = torch.Generator().manual_seed(4)
    scenario = paper_scenario(12, 4, generator)
    batch = scenario.as_batch()
    offload = one_hot_association(batch, best_link(batch))
    allocation = Allocation(offload, offload, kkt_cpu_split(batch, offload))
    assert evaluate(scenario, allocation.scenario(batch, 0)).mean >= float(computing_lower_bound(batch))


def test_from_links_matches_from_dense():
    dense = Scenario.from_dense([1.0, 2.0], [1.0], [[0.5], [0.0]])
    sparse = Scenario.from_links([1.0, 2.0], [1.0], [(0, 0, 0.5)])
    assert torch.equal(dense.gain, sparse.gain)
    assert sparse.links() == [(0, 0, 0.5)]


def test_make_feasible_repairs_arbitrary_output():
    generator = torch.Generator().manual_seed(5)
    scenario = paper_scenario(6, 3, generator, link_density=0.6)
    batch = scenario.as_batch()
    garbage = torch.randn(1, 6, 3, generator=generator, dtype=torch.float64) * 10
    garbage[0, 0, 0] = float("nan")
    repaired = make_feasible(batch, garbage.exp(), garbage.abs() * 5, garbage.abs())
    assert feasibility_violations(scenario, repaired.scenario(batch, 0)) == []
    # An underflowing power (rate exactly 0) cannot carry data: the repair drops that link.
    tiny = torch.full((1, 6, 3), 1e-320, dtype=torch.float64)
    repaired = make_feasible(batch, torch.ones(1, 6, 3, dtype=torch.float64), tiny)
    assert feasibility_violations(scenario, repaired.scenario(batch, 0)) == []


def test_filling_each_server_band_to_p_max_is_never_worse():
    generator = torch.Generator().manual_seed(6)
    batch = collate([paper_scenario(9, 3, generator) for _ in range(3)])
    offload = one_hot_association(batch, best_link(batch))
    weak = offload * torch.rand(batch.gain.shape, generator=generator, dtype=torch.float64) * 0.1
    filled = fill_server_power(batch, offload, weak)
    cpu = kkt_cpu_split(batch, offload)
    before = user_delays(batch, Allocation(offload, weak, cpu)).transmission
    after = user_delays(batch, Allocation(offload, filled, cpu)).transmission
    assert bool((after <= before * (1 + 1e-12)).all())
    assert bool((filled[offload == 0] == 0).all())
    # Every server that carries data now has its strongest sender at exactly p_max = 1.
    peak = filled.amax(-2)
    assert torch.allclose(peak[offload.sum(-2) > 0], torch.ones(()).double())


def test_a_lone_user_on_a_server_gets_full_power():
    scenario = Scenario.from_dense([0.5, 0.5], [1.0, 1.0], [[0.8, 0.0], [0.0, 0.3]], Params(p_max=2.0))
    batch = scenario.as_batch()
    offload = one_hot_association(batch, best_link(batch))
    filled = fill_server_power(batch, offload, offload * 1e-3)
    assert filled[0].tolist() == [[2.0, 0.0], [0.0, 2.0]]


def test_relaxation_is_exact_at_one_hot_offloads():
    generator = torch.Generator().manual_seed(7)
    batch = collate([paper_scenario(7, 3, generator), paper_scenario(4, 2, generator)])
    offload = one_hot_association(batch, best_link(batch))
    power = torch.rand(batch.gain.shape, generator=generator, dtype=torch.float64) * batch.link_mask
    exact = user_delays(batch, Allocation(offload, power * offload, kkt_cpu_split(batch, offload))).mean()
    relaxed = relaxed_user_delays(batch, offload, power, rate_floor=0.0, sqrt_eps=0.0).mean()
    assert torch.allclose(exact, relaxed, rtol=1e-12)


def test_normalise_maps_real_units_back_to_paper_proportions():
    generator = torch.Generator().manual_seed(8)
    paper = paper_scenario(10, 4, generator)
    real = to_real_units(paper, generator)
    canonical_paper, paper_scale = normalise(paper.as_batch())
    canonical_real, real_scale = normalise(real.as_batch())
    for name in ("task_size", "cpu", "gain", "bandwidth", "noise_power", "cycles_per_bit", "p_max"):
        assert torch.allclose(getattr(canonical_real, name), getattr(canonical_paper, name), rtol=1e-9), name
    # One feasible allocation, mapped to each unit system, has delays in the ratio bits / bandwidth.
    offload = one_hot_association(canonical_paper, best_link(canonical_paper))
    allocation = Allocation(offload, offload, kkt_cpu_split(canonical_paper, offload))
    real_delay = evaluate(real, denormalise(allocation, real_scale).scenario(real.as_batch(), 0)).mean
    paper_delay = evaluate(paper, denormalise(allocation, paper_scale).scenario(paper.as_batch(), 0)).mean
    ratio = float(real.task_size[0] / paper.task_size[0]) / real.params.bandwidth
    assert real_delay == pytest.approx(paper_delay * ratio, rel=1e-9)


def test_single_move_deltas_are_the_exact_change_of_the_total_delay():
    generator = torch.Generator().manual_seed(9)
    batch = collate([paper_scenario(6, 3, generator), paper_scenario(4, 2, generator, link_density=0.6)])
    association = best_link(batch)
    power = torch.rand(batch.gain.shape, generator=generator, dtype=torch.float64) * batch.link_mask

    def total(choice: torch.Tensor) -> torch.Tensor:
        offload = one_hot_association(batch, choice)
        return user_delays(batch, Allocation(offload, offload * power, kkt_cpu_split(batch, offload))).total()

    deltas = single_move_deltas(batch, association, power)
    base = total(association)
    for scenario in range(2):
        users, servers = int(batch.user_mask[scenario].sum()), int(batch.server_mask[scenario].sum())
        for user in range(users):
            for server in range(servers):
                value = float(deltas[scenario, user, server])
                if server == int(association[scenario, user]) or batch.gain[scenario, user, server] == 0:
                    assert value == math.inf
                    continue
                moved = association.clone()
                moved[scenario, user] = server
                assert value == pytest.approx(float(total(moved)[scenario] - base[scenario]), rel=1e-9, abs=1e-12)
    assert bool(torch.isinf(deltas[1, 4:]).all())
