"""One-hot offload, the per-server power fill and power control, against brute-force
transmission delays written with plain Python loops."""

from __future__ import annotations

import math
import random

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from service.core.problem.power import exclusive_sum, fill_server_power, grouped_power, one_hot, server_power_control
from service.core.problem.types import LOCAL, Batch, Params, Scenario, collate

LN2 = math.log(2.0)


def brute_group_delay(task: list[float], snr: list[float], fraction: list[float], bandwidth: float = 1.0) -> float:
    """sum_k d_k / (b log2(1 + SINR_k)) of members sharing one band, noise 1, powers as fractions."""
    received = [s * f for s, f in zip(snr, fraction)]
    total = 0.0
    for k, (bits, own) in enumerate(zip(task, received)):
        nats = math.log1p(own / (math.fsum(received[:k] + received[k + 1 :]) + 1.0))
        total += math.inf if nats == 0 else bits * LN2 / (bandwidth * nats)
    return total


def brute_server_transmission(batch: Batch, choice: list[int], power: list[float]) -> list[float]:
    """[S] each server's transmission delay with one-hot offload and idle links silent."""
    delays = []
    for server in range(batch.num_servers):
        links = [link for link in choice if link != LOCAL and int(batch.link_server[link]) == server]
        params = batch.params(int(batch.server_scenario[server]))
        task = [float(batch.task_size[int(batch.link_user[link])]) for link in links]
        snr = [float(batch.gain[link]) / params.noise_power for link in links]
        delays.append(brute_group_delay(task, snr, [power[link] for link in links], params.bandwidth))
    return delays


@st.composite
def associations(draw):
    """(batch, choice, power): 1-3 random scenarios of up to 8 users and 3 servers, power <= p_max."""
    rng = random.Random(draw(st.integers(0, 2**32 - 1)))
    noise = draw(st.sampled_from([1e-9, 1e-3, 1.0]))
    density = draw(st.sampled_from([1.0, 0.5]))
    local_share = draw(st.sampled_from([0.0, 0.5]))
    scenarios = []
    for _ in range(draw(st.integers(1, 3))):
        users, servers = rng.randint(1, 8), rng.randint(1, 3)
        gain = [
            [rng.uniform(0.01, 1.0) if rng.random() < density else 0.0 for _ in range(servers)] for _ in range(users)
        ]
        for row in gain:
            row[rng.randrange(servers)] = rng.uniform(0.01, 1.0)
        local = [rng.uniform(0.1, 1.0) if rng.random() < local_share else 0.0 for _ in range(users)]
        scenarios.append(
            Scenario.from_dense(
                [rng.uniform(0.05, 1.0) for _ in range(users)],
                [rng.uniform(0.1, 1.0) for _ in range(servers)],
                gain,
                Params(noise_power=noise, p_max=rng.choice([1.0, 0.2])),
                local,
            )
        )
    batch = collate(scenarios)
    options: list[list[int]] = [[] for _ in range(batch.num_users)]
    for link, user in enumerate(batch.link_user.tolist()):
        options[user].append(link)
    choice = [rng.choice(links + ([LOCAL] if batch.local_cpu[user] > 0 else [])) for user, links in enumerate(options)]
    power = [p * rng.choice([1.0, rng.uniform(0.01, 1.0), 1e-5]) for p in batch.per_link(batch.p_max).tolist()]
    return batch, torch.tensor(choice, dtype=torch.int64), torch.tensor(power, dtype=torch.float64)


def test_one_hot_marks_the_chosen_links_and_the_local_users():
    scenario = Scenario.from_dense(
        [1.0, 1.0, 1.0], [1.0, 1.0], [[1.0, 1.0], [0.0, 1.0], [1.0, 0.0]], local_cpu=[0.0, 0.0, 1.0]
    )
    offload, local = one_hot(scenario.as_batch(), torch.tensor([1, 2, LOCAL]))
    assert offload.tolist() == [0.0, 1.0, 1.0, 0.0]
    assert local.tolist() == [0.0, 0.0, 1.0]


def test_fill_scales_each_server_to_its_strongest_sender():
    # Server 0 carries users 0 (0.2 W) and 1 (0.1 W): factor 5, so 1.0 and 0.5. User 2 is
    # alone on server 1 at 0.3 W: full power. Link 1 (user 0 to server 1) is idle: 0.
    scenario = Scenario.from_dense([1.0, 1.0, 1.0], [1.0, 1.0], [[1.0, 1.0], [1.0, 0.0], [0.0, 1.0]])
    power = torch.tensor([0.2, 0.7, 0.1, 0.3], dtype=torch.float64)
    filled = fill_server_power(scenario.as_batch(), torch.tensor([0, 2, 3]), power)
    assert filled.tolist() == pytest.approx([1.0, 0.0, 0.5, 1.0], rel=1e-15)


@settings(max_examples=60, deadline=None)
@given(associations())
def test_fill_never_worsens_any_server(cell):
    batch, choice, power = cell
    filled = fill_server_power(batch, choice, power)
    before = brute_server_transmission(batch, choice.tolist(), power.tolist())
    after = brute_server_transmission(batch, choice.tolist(), filled.tolist())
    assert all(now <= then * (1 + 1e-12) for now, then in zip(after, before))
    carried = torch.zeros(batch.num_links, dtype=torch.bool)
    carried[choice[choice != LOCAL]] = True
    assert bool((filled[~carried] == 0).all())
    assert bool((filled <= batch.per_link(batch.p_max)).all())
    for server in range(batch.num_servers):
        on_server = carried & (batch.link_server == server)
        if on_server.any():
            assert float(filled[on_server].max()) == pytest.approx(float(batch.p_max[batch.server_scenario[server]]))


def test_exclusive_sum_leaves_a_lone_or_loud_member_exact_interference():
    values = torch.tensor([1e9, 1e-3, 5.0, 2.0, 3.0], dtype=torch.float64)
    group = torch.tensor([0, 0, 1, 2, 2])
    # Group 0: the loud member hears exactly 1e-3, not 1e9 + 1e-3 - 1e9.
    assert exclusive_sum(values, group, 3).tolist() == [1e-3, 1e9, 0.0, 3.0, 2.0]


def test_a_lone_member_sends_at_full_power():
    fraction, delay = server_power_control(
        torch.tensor([2.0], dtype=torch.float64), torch.tensor([1e9], dtype=torch.float64), torch.tensor([0]), 1
    )
    assert fraction.tolist() == [1.0]
    assert float(delay) == pytest.approx(2 / math.log2(1 + 1e9), rel=1e-14)


def test_two_members_reach_the_grid_optimum():
    # Raising both powers raises both SINRs, so one member sends at p_max; scan the other.
    task, snr = [0.4, 0.9], [0.8e9, 0.05e9]
    levels = torch.logspace(-8, 0, 2001, dtype=torch.float64).tolist()
    best = min(brute_group_delay(task, snr, pair) for level in levels for pair in ((level, 1.0), (1.0, level)))
    _, delay = server_power_control(
        torch.tensor(task, dtype=torch.float64),
        torch.tensor(snr, dtype=torch.float64),
        torch.tensor([0, 0]),
        1,
        steps=60,
    )
    assert best * (1 - 1e-3) <= float(delay) <= best * (1 + 1e-4)
    assert best < brute_group_delay(task, snr, [1.0, 1.0]) / 2  # full power is far off


@st.composite
def groups(draw):
    """(task, snr, group, count, bandwidth, initial): flat members of 1-4 groups."""
    rng = random.Random(draw(st.integers(0, 2**32 - 1)))
    count = rng.randint(1, 4)
    members = rng.randint(1, 10)
    group = (
        sorted(rng.randrange(count) for _ in range(members))
        if rng.random() < 0.5
        else [rng.randrange(count) for _ in range(members)]
    )
    snr_scale = draw(st.sampled_from([1e9, 1e3, 1.0]))
    return (
        torch.tensor([rng.uniform(0.05, 1.0) for _ in range(members)], dtype=torch.float64),
        torch.tensor([rng.uniform(0.01, 1.0) * snr_scale for _ in range(members)], dtype=torch.float64),
        torch.tensor(group, dtype=torch.int64),
        count,
        torch.tensor([rng.choice([1.0, 2.0]) for _ in range(count)], dtype=torch.float64),
        torch.tensor([rng.uniform(0.0, 1.0) for _ in range(members)], dtype=torch.float64),
    )


@settings(max_examples=60, deadline=None)
@given(groups())
def test_power_control_is_never_worse_than_its_starts_and_reports_its_delay(data):
    task, snr, group, count, bandwidth, initial = data
    fraction, delay = server_power_control(task, snr, group, count, bandwidth, steps=8, initial=initial)
    _, longer = server_power_control(task, snr, group, count, bandwidth, steps=20, initial=initial)
    assert bool(((fraction > 0) & (fraction <= 1)).all())
    for g in range(count):
        mine = [k for k in range(task.shape[0]) if int(group[k]) == g]
        if not mine:
            assert float(delay[g]) == 0.0
            continue
        sizes, snrs, band = [float(task[k]) for k in mine], [float(snr[k]) for k in mine], float(bandwidth[g])
        weakest = min(snrs)
        starts = [[weakest / s for s in snrs], [1.0] * len(mine), [float(initial[k]) for k in mine]]
        at_returned = brute_group_delay(sizes, snrs, [float(fraction[k]) for k in mine], band)
        assert float(delay[g]) == pytest.approx(at_returned, rel=1e-12)
        for start in starts:
            assert float(delay[g]) <= brute_group_delay(sizes, snrs, start, band) * (1 + 1e-12)
        assert float(longer[g]) <= float(delay[g])


@settings(max_examples=40, deadline=None)
@given(associations(), st.sampled_from([0, 3, 10]))
def test_grouped_power_never_worsens_a_server_and_silences_idle_links(cell, steps):
    batch, choice, power = cell
    tuned = grouped_power(batch, choice, power, steps)
    before = brute_server_transmission(batch, choice.tolist(), power.tolist())
    after = brute_server_transmission(batch, choice.tolist(), tuned.tolist())
    assert all(now <= then * (1 + 1e-12) for now, then in zip(after, before))
    carried = torch.zeros(batch.num_links, dtype=torch.bool)
    carried[choice[choice != LOCAL]] = True
    assert bool((tuned[~carried] == 0).all())
    assert bool((tuned[carried] > 0).all())
    assert bool((tuned <= batch.per_link(batch.p_max)).all())


def test_grouped_power_beats_full_power_where_interference_dominates():
    # Two users on one server with very different gains: lowering the strong one helps the
    # weak one far more than it costs (the grid test above, as a cell).
    scenario = Scenario.from_dense([0.4, 0.9], [1.0], [[0.8], [0.05]])
    batch = scenario.as_batch()
    full = torch.ones(2, dtype=torch.float64)
    tuned = grouped_power(batch, torch.tensor([0, 1]), full, steps=30)
    at_full = brute_server_transmission(batch, [0, 1], full.tolist())[0]
    assert brute_server_transmission(batch, [0, 1], tuned.tolist())[0] < at_full / 2
