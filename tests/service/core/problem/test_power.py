import math

import pytest
import torch

from service.core.problem import Allocation, Scenario, link_delays, server_power_control


def group_delay(task: torch.Tensor, gain: torch.Tensor, power: torch.Tensor) -> float:
    """Transmission delay of users sharing one server, by problem.link_delays."""
    scenario = Scenario(task, torch.ones(1, dtype=torch.float64), gain.reshape(-1, 1))
    offload = torch.ones(1, task.shape[0], 1, dtype=torch.float64)
    transmission, _ = link_delays(
        scenario.as_batch(), Allocation(offload, power.reshape(1, -1, 1), torch.ones_like(offload))
    )
    return float(transmission.sum())


def test_reported_delay_is_the_objective_of_the_returned_powers():
    generator = torch.Generator().manual_seed(0)
    task = torch.rand(5, generator=generator, dtype=torch.float64)
    gain = torch.rand(5, generator=generator, dtype=torch.float64)
    fraction, delay = server_power_control(task[None], gain[None] / 1e-9, torch.ones(1, 5, dtype=torch.bool))
    assert bool(((fraction > 0) & (fraction <= 1)).all())
    assert float(delay) == pytest.approx(group_delay(task, gain, fraction[0]), rel=1e-12)


def test_a_lone_member_sends_at_full_power():
    fraction, delay = server_power_control(
        torch.tensor([[2.0]], dtype=torch.float64), torch.tensor([[1e9]], dtype=torch.float64), torch.tensor([[True]])
    )
    assert fraction.tolist() == [[1.0]]
    assert float(delay) == pytest.approx(2 / math.log2(1 + 1e9), rel=1e-12)


def test_padding_slots_are_ignored():
    task = torch.tensor([[0.3, 5.0, 0.7]], dtype=torch.float64)
    snr = torch.tensor([[1e8, 1e9, 3e8]], dtype=torch.float64)
    members = torch.tensor([[True, False, True]])
    padded_fraction, padded_delay = server_power_control(task, snr, members)
    fraction, delay = server_power_control(task[:, [0, 2]], snr[:, [0, 2]], members[:, [0, 2]])
    assert padded_fraction[0, 1] == 0
    assert torch.allclose(padded_fraction[:, [0, 2]], fraction, rtol=1e-12)
    assert torch.allclose(padded_delay, delay, rtol=1e-12)


def test_two_members_reach_the_grid_optimum():
    # Raising both powers raises both SINRs, so one member sends at p_max; scan the other.
    task = torch.tensor([0.4, 0.9], dtype=torch.float64)
    gain = torch.tensor([0.8, 0.05], dtype=torch.float64)
    levels = torch.logspace(-8, 0, 2001, dtype=torch.float64).tolist()
    best = min(
        group_delay(task, gain, torch.tensor(pair, dtype=torch.float64))
        for level in levels
        for pair in ((level, 1.0), (1.0, level))
    )
    _, delay = server_power_control(task[None], gain[None] / 1e-9, torch.ones(1, 2, dtype=torch.bool), steps=60)
    assert float(delay) <= best * (1 + 1e-4)
    assert float(delay) >= best * (1 - 1e-3)
    assert best < group_delay(task, gain, torch.ones(2, dtype=torch.float64)) / 2  # full power is far off


def test_never_worse_than_the_given_start():
    generator = torch.Generator().manual_seed(1)
    task = torch.rand(2, 4, generator=generator, dtype=torch.float64)
    snr = torch.rand(2, 4, generator=generator, dtype=torch.float64) * 1e9
    start = torch.rand(2, 4, generator=generator, dtype=torch.float64)
    members = torch.ones(2, 4, dtype=torch.bool)
    _, delay = server_power_control(task, snr, members, steps=0, initial=start)
    _, longer = server_power_control(task, snr, members, steps=30, initial=start)
    for row in range(2):
        start_delay = group_delay(task[row], snr[row] * 1e-9, start[row])
        assert float(delay[row]) <= start_delay * (1 + 1e-12)
        assert float(longer[row]) <= float(delay[row])
