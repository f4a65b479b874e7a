import math
import random

import pytest
import torch
from hypothesis import example, given, settings
from hypothesis import strategies as st

from service.core.problem.feasibility import allocation_from_choice
from service.core.problem.objective import (
    DelayReport,
    computing_lower_bound,
    evaluate,
    kkt_cpu_split,
    link_delays,
    local_delays,
    others_at_server,
    relaxed_user_delays,
    server_computing_delay,
    transmission_rates,
    user_delays,
)
from service.core.problem.types import LOCAL, Allocation, Params, Scenario, collate
from tests.service.core.problem.cells import random_batch, random_shares

INF = math.inf
PROPERTY = settings(max_examples=60, deadline=None)


def hand_cell() -> Scenario:
    """sigma2 = 1, b = 2, c = 1, p_max = 1; d = [4, 2, 3], f = [2, 1], u2 has f_loc = 1.5.
    Links in (user, server) order: e0 = (0, 0) g 3, e1 = (1, 0) g 1, e2 = (1, 1) g 7, e3 = (2, 1) g 15."""
    return Scenario.from_links(
        [4.0, 2.0, 3.0],
        [2.0, 1.0],
        [0, 1, 1, 2],
        [0, 0, 1, 1],
        [3.0, 1.0, 7.0, 15.0],
        Params(bandwidth=2.0, noise_power=1.0, cycles_per_bit=1.0, p_max=1.0),
        local_cpu=[0.0, 0.0, 1.5],
    )


def tensor(*values: float) -> torch.Tensor:
    return torch.tensor(values, dtype=torch.float64)


# Allocation A: u0 whole on e0, u1 whole on e2, u2 whole local; idle links silent.
ALLOCATION_A = Allocation(tensor(1, 0, 1, 0), tensor(1, 0, 1, 0), tensor(2, 0, 1, 0), tensor(0, 0, 1))
# Allocation B: u1 half on each server, u2 half local and half on e3 at power 1/15 (received 1).
ALLOCATION_B = Allocation(
    tensor(1, 0.5, 0.5, 0.5), tensor(1, 0.5, 0.5, 1 / 15), tensor(1.5, 0.5, 0.6, 0.4), tensor(0, 0, 0.5)
)


def test_hand_cell_without_interference():
    # e0: SINR 3 / (0 + 1) = 3, r = 2 log2 4 = 4: u0 = 4/4 + 4/2 = 3.
    # e2: SINR 7 / 1 = 7, r = 2 log2 8 = 6: u1 = 2/6 + 2/1. u2 local: 1 * 3 / 1.5 = 2.
    report = evaluate(hand_cell(), ALLOCATION_A)
    assert report.transmission.tolist() == pytest.approx([1.0, 1 / 3, 0.0], rel=1e-15)
    assert report.computing.tolist() == pytest.approx([2.0, 2.0, 2.0], rel=1e-15)
    assert report.total == pytest.approx(22 / 3, rel=1e-15)
    assert report.mean == pytest.approx(22 / 9, rel=1e-15)
    assert report.max == pytest.approx(3.0, rel=1e-15)
    assert report.finite


def test_hand_cell_with_interference_and_split_shares():
    batch = hand_cell().as_batch()
    # Received: e0 3, e1 0.5, e2 3.5, e3 1. SINRs: 3/1.5 = 2, 0.5/4 = 1/8, 3.5/2 = 1.75, 1/4.5 = 2/9.
    rates = transmission_rates(batch, ALLOCATION_B.power)
    expected = [2 * math.log2(3), 2 * math.log2(9 / 8), 2 * math.log2(2.75), 2 * math.log2(11 / 9)]
    assert rates.tolist() == pytest.approx(expected, rel=1e-14)
    transmission, computing = link_delays(batch, ALLOCATION_B)
    # Bits: 4, 1, 1, 1.5; computing c d x / f: 4/1.5, 1/0.5, 1/0.6, 1.5/0.4.
    assert transmission.tolist() == pytest.approx(
        [4 / r for r in expected[:1]] + [1 / expected[1], 1 / expected[2], 1.5 / expected[3]], rel=1e-14
    )
    assert computing.tolist() == pytest.approx([8 / 3, 2.0, 5 / 3, 3.75], rel=1e-14)
    # Local: 1 * 3 * 0.5 / 1.5 = 1.
    assert local_delays(batch, ALLOCATION_B).tolist() == pytest.approx([0.0, 0.0, 1.0], rel=1e-15)
    delays = user_delays(batch, ALLOCATION_B)
    assert delays.computing.tolist() == pytest.approx([8 / 3, 2 + 5 / 3, 3.75 + 1.0], rel=1e-14)


def test_zero_shares_contribute_nothing_and_starved_shares_are_infinite():
    batch = hand_cell().as_batch()
    # e1 carries nothing: no rate, no CPU, still 0. e2 carries data without power: +inf.
    starved = Allocation(tensor(1, 0, 1, 0), tensor(1, 0, 0, 0), tensor(2, 0, 1, 0), tensor(0, 0, 1))
    transmission, computing = link_delays(batch, starved)
    assert transmission.tolist() == [1.0, 0.0, INF, 0.0]
    assert computing.tolist() == [2.0, 0.0, 2.0, 0.0]  # computing is unaffected: 4/2, 2/1
    no_cpu = Allocation(tensor(1, 0, 1, 0), tensor(1, 0, 1, 0), tensor(0, 0, 1, 0), tensor(0, 0, 1))
    assert link_delays(batch, no_cpu)[1].tolist()[:2] == [INF, 0.0]
    # A local share on a device without a CPU is infinite; a zero local share is 0.
    local = Allocation(tensor(0.5, 0, 1, 0), tensor(1, 0, 1, 0), tensor(2, 0, 1, 0), tensor(0.5, 0, 1))
    assert local_delays(batch, local).tolist() == [INF, 0.0, 2.0]


def test_per_scenario_summaries_follow_the_offsets():
    # Second cell: d = 1, f = 1, g = 1, sigma2 = 1, b = 1: r = log2 2 = 1, D = 1/1 + 1/1 = 2.
    single = Scenario.from_links([1.0], [1.0], [0], [0], [1.0], Params(noise_power=1.0))
    batch = collate([hand_cell(), single])
    allocation = Allocation(
        torch.cat([ALLOCATION_A.offload, tensor(1)]),
        torch.cat([ALLOCATION_A.power, tensor(1)]),
        torch.cat([ALLOCATION_A.cpu_share, tensor(1)]),
        torch.cat([ALLOCATION_A.local_offload, tensor(0)]),
    )
    delays = user_delays(batch, allocation)
    assert delays.total().tolist() == pytest.approx([22 / 3, 2.0], rel=1e-15)
    assert delays.mean().tolist() == pytest.approx([22 / 9, 2.0], rel=1e-15)
    assert delays.max().tolist() == pytest.approx([3.0, 2.0], rel=1e-15)


def test_kkt_split_and_server_delay_by_hand():
    batch = hand_cell().as_batch()
    # Allocation B's offload: s0 roots sqrt(4 * 1) = 2 and sqrt(2 * .5) = 1, f = 2 -> 4/3, 2/3;
    # s1 roots 1 and sqrt(1.5), f = 1 -> 1 / (1 + sqrt 1.5), sqrt 1.5 / (1 + sqrt 1.5).
    root = math.sqrt(1.5)
    assert kkt_cpu_split(batch, ALLOCATION_B.offload).tolist() == pytest.approx(
        [4 / 3, 2 / 3, 1 / (1 + root), root / (1 + root)], rel=1e-15
    )
    # c (sum roots)^2 / f: (2 + 1)^2 / 2 = 4.5 and (1 + sqrt 1.5)^2 / 1.
    assert server_computing_delay(batch, ALLOCATION_B.offload).tolist() == pytest.approx(
        [4.5, (1 + root) ** 2], rel=1e-15
    )
    # Idle links get nothing; a server without load gives nothing.
    assert kkt_cpu_split(batch, tensor(1, 0, 0, 0)).tolist() == [2.0, 0.0, 0.0, 0.0]


def test_lower_bound_by_hand():
    # c (2 + sqrt 2 + sqrt 3)^2 / (3 (2 + 1 + 1.5)); allocation A's mean 22/9 is above it.
    bound = float(computing_lower_bound(hand_cell().as_batch())[0])
    assert bound == pytest.approx((2 + math.sqrt(2) + math.sqrt(3)) ** 2 / 13.5, rel=1e-15)
    assert bound <= 22 / 9
    # Tight for two users on one server under KKT with no transmission cost: d = [4, 1], f = 3.
    two = Scenario.from_links([4.0, 1.0], [3.0], [0, 1], [0, 0], [1.0, 1.0]).as_batch()
    assert float(computing_lower_bound(two)[0]) == pytest.approx(9 / 6, rel=1e-15)
    assert float(server_computing_delay(two, tensor(1, 1))[0]) / 2 == pytest.approx(9 / 6, rel=1e-15)


def test_loudest_link_hears_the_exact_interference():
    # Total minus own would lose the 1e-3 next to 1e20 and give SINR 1e20 instead of 1e20 / 1.001.
    batch = Scenario.from_links([1.0, 1.0], [1.0], [0, 1], [0, 0], [1e20, 1e-3], Params(noise_power=1.0)).as_batch()
    assert others_at_server(batch, batch.gain).tolist() == [1e-3, 1e20]
    rate = transmission_rates(batch, tensor(1, 1))
    assert float(rate[0]) == pytest.approx(math.log2(1 + 1e20 / 1.001), rel=1e-15)


def reference_user_delays(scenario: Scenario, allocation: Allocation) -> list[float]:
    """The objective of docs/API.md ("The model") with plain loops over the dense N x M matrix."""
    n, m = scenario.num_users, scenario.num_servers
    p = scenario.params
    gain = [[0.0] * m for _ in range(n)]
    x, power, cpu = ([[0.0] * m for _ in range(n)] for _ in range(3))
    for e in range(scenario.num_links):
        i, j = int(scenario.link_user[e]), int(scenario.link_server[e])
        gain[i][j] = float(scenario.gain[e])
        x[i][j], power[i][j] = float(allocation.offload[e]), float(allocation.power[e])
        cpu[i][j] = float(allocation.cpu_share[e])
    delays = []
    for i in range(n):
        d = float(scenario.task_size[i])
        total = 0.0
        for j in range(m):
            if gain[i][j] == 0 or x[i][j] == 0:
                continue
            interference = sum(power[k][j] * gain[k][j] for k in range(n) if k != i)
            rate = p.bandwidth * math.log2(1 + power[i][j] * gain[i][j] / (interference + p.noise_power))
            total += d * x[i][j] / rate if rate > 0 else INF
            total += p.cycles_per_bit * d * x[i][j] / cpu[i][j] if cpu[i][j] > 0 else INF
        share, device = float(allocation.local_offload[i]), float(scenario.local_cpu[i])
        if share > 0:
            total += p.cycles_per_bit * d * share / device if device > 0 else INF
        delays.append(total)
    return delays


@PROPERTY
@given(seed=st.integers(0, 2**31), scenarios=st.integers(1, 3))
def test_user_delays_match_the_loop_reference(seed, scenarios):
    batch = random_batch(seed, scenarios)
    rng = random.Random(seed + 1)
    allocation = Allocation(
        random_shares(rng, batch.num_links),
        random_shares(rng, batch.num_links),
        random_shares(rng, batch.num_links),
        random_shares(rng, batch.num_users, 0.5),
    )
    delays = user_delays(batch, allocation).per_user
    for b in range(batch.num_scenarios):
        u0, u1 = int(batch.user_offsets[b]), int(batch.user_offsets[b + 1])
        expected = reference_user_delays(batch.scenario(b), allocation.scenario(batch, b))
        # The vectorised interference sums in another order than the loop: float64 rounding
        # differs by a few ulps per term (hypothesis found 2.5e-12 relative), never more.
        assert delays[u0:u1].tolist() == pytest.approx(expected, rel=1e-10)


def random_choice(batch, rng: random.Random) -> torch.Tensor:
    """[U] one option per user: one of its links, or LOCAL when it has a local CPU."""
    choice = []
    for i in range(batch.num_users):
        options = torch.nonzero(batch.link_user == i).flatten().tolist()
        if bool(batch.has_local[i]):
            options.append(LOCAL)
        choice.append(rng.choice(options))
    return torch.tensor(choice, dtype=torch.int64)


@PROPERTY
@given(seed=st.integers(0, 2**31), scenarios=st.integers(1, 3))
def test_lower_bound_holds_on_random_feasible_allocations(seed, scenarios):
    batch = random_batch(seed, scenarios)
    rng = random.Random(seed + 2)
    # Random positive shares per user (links and local CPU), normalised; random CPU split.
    offload = random_shares(rng, batch.num_links, 0.2)
    local = random_shares(rng, batch.num_users, 0.2) * batch.has_local
    stranded = (torch.zeros(batch.num_users, dtype=torch.float64).index_add_(0, batch.link_user, offload) + local) == 0
    local = torch.where(stranded & batch.has_local, torch.ones_like(local), local)
    first = torch.full((batch.num_users,), -1, dtype=torch.int64).scatter_reduce_(
        0, batch.link_user, torch.arange(batch.num_links), "amax", include_self=True
    )
    fix = stranded & ~batch.has_local
    offload[first[fix]] = 1.0
    row = torch.zeros(batch.num_users, dtype=torch.float64).index_add_(0, batch.link_user, offload) + local
    offload, local = offload / row[batch.link_user], local / row
    weight = random_shares(rng, batch.num_links, 0.0) * (offload > 0)
    load = torch.zeros(batch.num_servers, dtype=torch.float64).index_add_(0, batch.link_server, weight)
    cpu = weight / load.clamp(min=1e-300)[batch.link_server] * batch.cpu[batch.link_server]
    power = random_shares(rng, batch.num_links, 0.0) * batch.per_link(batch.p_max) / 4
    allocation = Allocation(offload, power, cpu, local)
    mean = user_delays(batch, allocation).mean()
    assert bool((computing_lower_bound(batch) <= mean * (1 + 1e-12)).all())


def exact_at_choice(batch, choice, power):
    allocation = allocation_from_choice(batch, choice)
    return allocation, user_delays(
        batch,
        Allocation(allocation.offload, power * allocation.offload, allocation.cpu_share, allocation.local_offload),
    )


def _slowest_inverse_rate(batch, exact) -> float:
    """max over users that send of 1 / rate (their one-hot transmission delay over their task)."""
    carrying = exact.transmission > 0
    return float((exact.transmission[carrying] / batch.task_size[carrying]).max()) if bool(carrying.any()) else 0.0


def _idle_cpu_weight(batch, allocation, sqrt_eps: float) -> float:
    """max over servers with a carrying link of (idle links) sqrt(eps) / (carrying links' sum of sqrt(d))."""
    idle = allocation.offload == 0
    root = batch.task_size[batch.link_user].sqrt()
    carried = torch.zeros(batch.num_servers, dtype=root.dtype).index_add_(0, batch.link_server, root * ~idle)
    idle_links = torch.zeros(batch.num_servers, dtype=root.dtype).index_add_(0, batch.link_server, idle.to(root.dtype))
    served = carried > 0
    return float((idle_links[served] * math.sqrt(sqrt_eps) / carried[served]).max()) if bool(served.any()) else 0.0


@PROPERTY
@given(seed=st.integers(0, 2**31), scenarios=st.integers(1, 3))
@example(seed=38938, scenarios=2)
@example(seed=0, scenarios=3)
def test_relaxation_equals_the_exact_objective_at_one_hot_offloads(seed, scenarios):
    batch = random_batch(seed, scenarios)
    rng = random.Random(seed + 3)
    power = random_shares(rng, batch.num_links, 0.0) * batch.per_link(batch.p_max)
    allocation, exact = exact_at_choice(batch, random_choice(batch, rng), power)
    relaxed = relaxed_user_delays(batch, allocation.offload, allocation.local_offload, power, 0.0, 0.0)
    assert relaxed.transmission.tolist() == pytest.approx(exact.transmission.tolist(), rel=1e-12)
    assert relaxed.computing.tolist() == pytest.approx(exact.computing.tolist(), rel=1e-12)
    # With the training floors it stays within their size of the exact value. The rate floor
    # moves a user's transmission delay d / r by at most floor / r of it (seed 38938: a nearly
    # starved link, r = 1e-4, so 1e-5). The square root's epsilon gives each idle link a CPU
    # weight sqrt(eps) beside the carrying links' sum of sqrt(d), so a server's computing
    # delays grow by at most (its idle links) sqrt(eps) / (that sum) (seed 0: 6e-7).
    rate_floor, sqrt_eps = 1e-9, 1e-12
    floored = relaxed_user_delays(batch, allocation.offload, allocation.local_offload, power, rate_floor, sqrt_eps)
    bound = rate_floor * _slowest_inverse_rate(batch, exact) + _idle_cpu_weight(batch, allocation, sqrt_eps) + 1e-12
    assert floored.mean().tolist() == pytest.approx(exact.mean().tolist(), rel=bound)


def test_relaxation_weights_interference_by_offload():
    # Conditional powers [1, .5, .5, 1/15] receive [3, .5, 3.5, 1]; weighted by offload
    # [1, .5, .5, .5] they are heard as [3, .25, 1.75, .5]. e0 hears 0.25: SINR 3 / 1.25.
    batch = hand_cell().as_batch()
    relaxed = relaxed_user_delays(batch, ALLOCATION_B.offload, ALLOCATION_B.local_offload, ALLOCATION_B.power, 0.0, 0.0)
    # u0: 4 / (2 log2 3.4) + c 4 / f, f = KKT 4/3 (see the KKT hand test): 3.
    assert float(relaxed.per_user[0]) == pytest.approx(2 / math.log2(3.4) + 3.0, rel=1e-14)


def test_relaxation_gradients_stay_finite_where_links_starve():
    # A carrying link without power, an idle link, a 1e-14 gain and a tiny task.
    batch = Scenario.from_links(
        [1e-9, 0.5, 0.3],
        [0.4, 0.9],
        [0, 0, 1, 2, 2],
        [0, 1, 0, 0, 1],
        [0.3, 1e-14, 0.6, 0.2, 0.8],
        Params(noise_power=1.0),
        local_cpu=[0.0, 0.0, 0.5],
    ).as_batch()
    scores = torch.tensor([0.2, -1.0, 0.0, 0.4, 0.1], dtype=torch.float64, requires_grad=True)
    raw_power = torch.tensor([0.0, 0.5, 1.0, 0.3, 0.7], dtype=torch.float64, requires_grad=True)
    local_score = torch.tensor([0.0, 0.0, 0.3], dtype=torch.float64, requires_grad=True)
    offload = torch.softmax(scores[:2], 0)
    local = torch.softmax(torch.stack([scores[3], scores[4], local_score[2]]), 0)
    offload = torch.cat([offload, torch.ones(1, dtype=torch.float64), local[:2]])
    local_offload = torch.cat([torch.zeros(2, dtype=torch.float64), local[2:]])
    loss = relaxed_user_delays(batch, offload, local_offload, raw_power * 1.0).mean().sum()
    loss.backward()
    assert torch.isfinite(loss)
    for grad in (scores.grad, raw_power.grad, local_score.grad):
        assert bool(torch.isfinite(grad).all())


def test_exact_objective_backpropagates_through_idle_and_silent_links():
    batch = hand_cell().as_batch()
    power = ALLOCATION_A.power.clone().requires_grad_(True)
    offload = ALLOCATION_A.offload.clone().requires_grad_(True)
    total = user_delays(batch, Allocation(offload, power, ALLOCATION_A.cpu_share, ALLOCATION_A.local_offload)).total()
    total.sum().backward()
    assert bool(torch.isfinite(power.grad).all()) and bool(torch.isfinite(offload.grad).all())
    assert float(power.grad[0]) < 0  # more power on a lone link only helps


def test_delay_report_of_an_empty_cell():
    report = DelayReport(torch.zeros(0, dtype=torch.float64), torch.zeros(0, dtype=torch.float64))
    assert (report.mean, report.total, report.max, report.finite) == (0.0, 0.0, 0.0, True)
