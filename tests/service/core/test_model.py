"""Tests of the edge-list LOGNN: graph structures, features against plain-loop references,
batching, permutation equivariance, unit-freeness, extreme inputs, config round-trip and
gradients."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from service.core.model import (
    COUNT_BOUND,
    COUNT_SCALE,
    LOG_BOUND,
    LOG_SCALE,
    LOGNN,
    SNR_FLOOR,
    LinkOutputs,
    LOGNNConfig,
    feature_sizes,
    features,
    link_graph,
    server_max,
    server_sums,
    user_max,
    user_min,
    weighted_sum,
)
from service.core.problem.types import Params, Scenario, collate

CANONICAL = Params(bandwidth=1.0, noise_power=1.0, cycles_per_bit=1.0, p_max=1.0)
CONFIGS = [
    LOGNNConfig(),
    LOGNNConfig(link_messages=not LOGNNConfig().link_messages),
    LOGNNConfig(features="minimal", layers=1),
    LOGNNConfig(layers=3, hidden=16),
]


def random_cell(
    users: int,
    servers: int,
    generator: torch.Generator,
    density: float = 1.0,
    local_share: float = 0.0,
    params: Params = CANONICAL,
) -> Scenario:
    """A canonical-unit cell: SNRs log-uniform in 1e-3..1e9, CPUs in 0.03..30, some links
    dropped (every user keeps at least one) and some users with a local CPU."""
    snr = 10 ** (torch.rand(users, servers, generator=generator, dtype=torch.float64) * 12 - 3)
    keep = torch.rand(users, servers, generator=generator) < density
    keep[torch.arange(users), torch.randint(servers, (users,), generator=generator)] = True
    task = torch.rand(users, generator=generator, dtype=torch.float64) + 0.05
    cpu = 10 ** (torch.rand(servers, generator=generator, dtype=torch.float64) * 3 - 1.5)
    local = torch.where(
        torch.rand(users, generator=generator) < local_share,
        torch.rand(users, generator=generator, dtype=torch.float64) + 0.1,
        torch.zeros(users, dtype=torch.float64),
    )
    return Scenario.from_dense(task / (2 * task.mean()), cpu, snr * keep, params=params, local_cpu=local)


def model(config: LOGNNConfig = LOGNNConfig(), seed: int = 0) -> LOGNN:
    torch.manual_seed(seed)
    return LOGNN(config).eval()


# --- graph structures and reductions ------------------------------------------------------


def test_link_graph_block_entries_name_each_target_its_links():
    # 2 users, 2 servers, links (0,0), (0,1), (1,1): user 0 has links 0, 1; user 1 link 2;
    # server 0 has link 0, server 1 links 1, 2. Node table rows: users 0, 1, servers 2, 3.
    batch = Scenario.from_links([1.0, 1.0], [1.0, 1.0], [0, 0, 1], [0, 1, 1], [1.0, 2.0, 3.0], CANONICAL).as_batch()
    graph = link_graph(batch)
    assert graph.block_rows.tolist() == [0, 2, 3, 4, 6]
    assert graph.block_links.tolist() == [0, 1, 2, 0, 1, 2]
    assert graph.block_nodes.tolist() == [2, 3, 3, 0, 0, 1]
    assert graph.block_targets.tolist() == [0, 0, 2, 4, 6, 6]
    assert graph.block_sources.tolist() == [5, 7, 7, 1, 1, 3]
    assert graph.head_pairs.tolist() == [[0, 5], [0, 7], [2, 7]]
    assert graph.user_degree.tolist() == [2, 1] and graph.server_degree.tolist() == [1, 2]


def test_link_graph_indices_do_not_overflow_the_narrow_sort_key():
    # 40000 users on 3 servers: node-table rows of servers reach 40002 > int16's 32767, while
    # the sort by server runs on int16 keys.
    users = 40_000
    batch = Scenario.from_links(
        torch.ones(users), torch.ones(3), torch.arange(users), torch.arange(users) % 3, torch.ones(users), CANONICAL
    ).as_batch()
    graph = link_graph(batch)
    server_side = graph.block_targets[users:]
    assert server_side.min().item() == 2 * users and server_side.max().item() == 2 * (users + 2)
    assert graph.block_sources[:users].max().item() == 2 * (users + 2) + 1


@settings(max_examples=30, deadline=None)
@given(st.integers(1, 6), st.integers(1, 5), st.integers(0, 10_000), st.floats(0.2, 1.0))
def test_reductions_match_plain_loops(users, servers, seed, density):
    generator = torch.Generator().manual_seed(seed)
    batch = random_cell(users, servers, generator, density).as_batch()
    graph = link_graph(batch)
    values = torch.randn(batch.num_links, generator=generator)
    pairs = list(zip(batch.link_user.tolist(), batch.link_server.tolist(), values.tolist()))
    for i in range(users):
        mine = [v for u, _, v in pairs if u == i]
        assert user_max(values, graph)[i].item() == pytest.approx(max(mine))
        assert user_min(values, graph)[i].item() == pytest.approx(min(mine))
    for j in range(servers):
        theirs = [v for _, s, v in pairs if s == j]
        expected = max(theirs) if theirs else -math.inf
        assert server_max(values, graph)[j].item() == pytest.approx(expected)
        assert server_sums(values.double().unsqueeze(0), graph)[0, j].item() == pytest.approx(sum(theirs), abs=1e-9)


@settings(max_examples=30, deadline=None)
@given(st.integers(1, 6), st.integers(1, 5), st.integers(0, 10_000))
def test_block_weighted_sum_matches_plain_loops(users, servers, seed):
    generator = torch.Generator().manual_seed(seed)
    batch = random_cell(users, servers, generator, 0.6).as_batch()
    graph = link_graph(batch)
    weights = torch.rand(2 * batch.num_links, generator=generator, dtype=torch.float64)
    values = torch.randn(users + servers, 3, generator=generator, dtype=torch.float64)
    pooled = weighted_sum(graph.block_rows, graph.block_nodes, weights, values)
    expected = torch.zeros(users + servers, 3, dtype=torch.float64)
    for k in range(2 * batch.num_links):  # the same (target, neighbour) pairs, in any order
        link = int(graph.block_links[k])
        user, server = int(batch.link_user[link]), users + int(batch.link_server[link])
        target, neighbour = (user, server) if k < batch.num_links else (server, user)
        assert int(graph.block_nodes[k]) == neighbour
        expected[target] += weights[k] * values[neighbour]
    torch.testing.assert_close(pooled, expected)


# --- features -----------------------------------------------------------------------------


def reference_features(scenario: Scenario) -> tuple[list[list[float]], list[list[float]], list[list[float]]]:
    """The features' quantities with plain loops, straight from the docstring of regime_features:
    (user rows, server rows, link rows), each row a node's or link's feature list."""
    p = scenario.params
    n, m = scenario.num_users, scenario.num_servers
    d, f, loc = scenario.task_size.tolist(), scenario.cpu.tolist(), scenario.local_cpu.tolist()
    links = list(zip(scenario.link_user.tolist(), scenario.link_server.tolist(), scenario.gain.tolist()))
    snr = [max(g * p.p_max / p.noise_power, SNR_FLOOR) for _, _, g in links]
    tx = [1 / (p.bandwidth * math.log2(1 + s)) for s in snr]
    tc = [p.cycles_per_bit / f[j] for _, j, _ in links]
    t = [a + b for a, b in zip(tx, tc)]
    mine = [[e for e, (u, _, _) in enumerate(links) if u == i] for i in range(n)]
    theirs = [[e for e, (_, s, _) in enumerate(links) if s == j] for j in range(m)]
    least = [min((t[e] for e in mine[i]), default=math.inf) for i in range(n)]
    best = [t[e] == least[u] for e, (u, _, _) in enumerate(links)]

    def others(e, weight):
        u, j, _ = links[e]
        return sum(weight(k) for k in theirs[j] if links[k][0] != u)

    estimate = []
    rows = []
    for e, (u, j, _) in enumerate(links):
        interference = others(e, lambda k: snr[k])
        best_interference = others(e, lambda k: snr[k] if best[k] else 0.0)
        load = others(e, lambda k: math.sqrt(d[links[k][0]]) if best[k] else 0.0)
        crowding = 1 + 2 * load / math.sqrt(d[u])
        sinr = max(snr[e] / (1 + best_interference), SNR_FLOOR)
        estimate.append(1 / (p.bandwidth * math.log2(1 + sinr)) + crowding * tc[e])
        rows.append(
            [
                math.log(snr[e]),
                math.log(snr[e] / max(snr[k] for k in mine[u])),
                math.log(snr[e] / max(snr[k] for k in theirs[j])),
                math.log(tx[e] / tc[e]),
                math.log(snr[e] / (1 + interference)),
                math.log(sinr),
                math.log(t[e] / least[u]),
                math.log(crowding),
            ]
        )
    for e, (u, _, _) in enumerate(links):
        rows[e].append(math.log(estimate[e] / min(estimate[k] for k in mine[u])))

    mean_d = sum(d) / n
    mean_root = sum(math.sqrt(x) for x in d) / n
    users = []
    for i in range(n):
        local = _log((p.cycles_per_bit / loc[i]) / least[i]) if loc[i] > 0 else 0.0
        best_snr = max((snr[e] for e in mine[i]), default=0.0)
        users.append(
            [
                math.log(d[i] / mean_d),
                local,
                _log(best_snr),
                math.log(p.bandwidth * least[i]),
                float(loc[i] > 0),
                math.log(1 + len(mine[i])),
            ]
        )
    servers = []
    for j in range(m):
        chosen = [e for e in theirs[j] if best[e]]
        servers.append(
            [
                math.log(f[j] / (sum(f) / m)),
                math.log(f[j] / (p.cycles_per_bit * p.bandwidth)),
                _log(max((snr[e] for e in theirs[j]), default=0.0)),
                math.log(1 + len(theirs[j])),
                math.log(1 + len(chosen)),
                math.log(1 + sum(math.sqrt(d[links[e][0]]) for e in chosen) / mean_root),
            ]
        )
    return _scale(users, 4), _scale(servers, 3), _scale(rows, 6)


def _log(x: float) -> float:
    return math.log(x) if x > 0 else -math.inf


def _scale(rows: list[list[float]], logs: int) -> list[list[float]]:
    def one(k, x):
        if k < logs:
            return min(max(x / LOG_SCALE, -LOG_BOUND), LOG_BOUND)
        return min(max(x / COUNT_SCALE, 0.0), COUNT_BOUND)

    return [[one(k, x) for k, x in enumerate(row)] for row in rows]


def _no_near_ties(scenario: Scenario) -> bool:
    """False when two of a user's links have lone delays equal to float32 but not exactly
    (the model decides "best" in float32, the reference in float64)."""
    snr = scenario.gain.tolist()
    f = scenario.cpu.tolist()
    t = [1 / math.log2(1 + max(s, SNR_FLOOR)) + 1 / f[j] for s, j in zip(snr, scenario.link_server.tolist())]
    by_user = {}
    for e, u in enumerate(scenario.link_user.tolist()):
        by_user.setdefault(u, []).append(t[e])
    for values in by_user.values():
        for a in values:
            for b in values:
                if a != b and abs(a - b) < 1e-4 * max(a, b):
                    return False
    return True


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 5), st.integers(1, 4), st.integers(0, 10_000), st.floats(0.3, 1.0), st.floats(0.0, 1.0))
def test_regime_features_match_plain_loop_reference(users, servers, seed, density, local_share):
    scenario = random_cell(users, servers, torch.Generator().manual_seed(seed), density, local_share)
    assume(_no_near_ties(scenario))
    batch = scenario.as_batch()
    got = features(batch, link_graph(batch), "regime")
    expected_user, expected_server, expected_link = reference_features(scenario)
    torch.testing.assert_close(got.user.T, torch.tensor(expected_user, dtype=torch.float32), atol=2e-5, rtol=1e-4)
    torch.testing.assert_close(got.server.T, torch.tensor(expected_server, dtype=torch.float32), atol=2e-5, rtol=1e-4)
    torch.testing.assert_close(got.link.T, torch.tensor(expected_link, dtype=torch.float32), atol=2e-5, rtol=1e-4)


def test_regime_features_by_hand():
    # One user, two servers; d = 1 (mean 1), f = (1, 4), snr = (1, 3), b = c = p_max = sigma2 = 1.
    # Lone times per bit: link 0: 1/log2(2) + 1/1 = 2; link 1: 1/log2(4) + 1/4 = 0.75 (best).
    # No other users, so I = I* = L = 0, crowding k = 1 and the estimate equals the lone time.
    batch = Scenario.from_links([1.0], [1.0, 4.0], [0, 0], [0, 1], [1.0, 3.0], CANONICAL).as_batch()
    link = features(batch, link_graph(batch)).link
    # Rows 0 (ln snr), 3 (ln(tx/tc)), 6 (lone regret ln(t/least)), 7 (ln k), 8 (estimate regret).
    assert link[0].tolist() == pytest.approx([0.0, math.log(3) / LOG_SCALE], abs=1e-6)
    assert link[3].tolist() == pytest.approx([0.0, math.log(0.5 / 0.25) / LOG_SCALE], abs=1e-6)
    assert link[6].tolist() == pytest.approx([math.log(2 / 0.75) / COUNT_SCALE, 0.0], abs=1e-6)
    assert link[7].tolist() == pytest.approx([0.0, 0.0], abs=1e-7)
    assert link[8].tolist() == pytest.approx(link[6].tolist(), abs=1e-6)
    server = features(batch, link_graph(batch)).server
    # Server features: ln(f / mean f) with mean 2.5; users whose best is the server: (0, 1).
    assert server[0].tolist() == pytest.approx([math.log(1 / 2.5) / LOG_SCALE, math.log(4 / 2.5) / LOG_SCALE], abs=1e-6)
    assert server[4].tolist() == pytest.approx([0.0, math.log(2) / COUNT_SCALE], abs=1e-6)


@pytest.mark.parametrize("feature_set", ["regime", "minimal"])
def test_features_are_unit_free(feature_set):
    # The scale rules of docs/API.md ("Units"): gain and noise together, p_max and noise together, CPU, local CPU
    # and cycles per bit together, bandwidth and CPU together, and task sizes (relative to
    # their mean) all cancel in every feature.
    generator = torch.Generator().manual_seed(3)
    base = random_cell(6, 3, generator, 0.7, 0.5)
    scaled = Scenario.from_links(
        base.task_size * 1e6,
        base.cpu * 3e6 * 700,
        base.link_user,
        base.link_server,
        base.gain * 1e-11,
        Params(bandwidth=3e6, noise_power=1e-11 * 0.2, cycles_per_bit=700.0, p_max=0.2),
        local_cpu=base.local_cpu * 3e6 * 700,
    )
    one, other = (features(s.as_batch(), link_graph(s.as_batch()), feature_set) for s in (base, scaled))
    for a, b in zip(one, other):
        torch.testing.assert_close(a, b, atol=3e-6, rtol=1e-5)


def extreme_batch():
    """Canonical cells at the edges: SNRs 1e-12 and 1e15 on one server, a task ratio of 1e-6,
    CPUs from 1e-6 to 1e6, a user with only a local CPU and no link, a server with no link,
    and a cell with one server."""
    edges = Scenario.from_links(
        task_size=[1e-6, 1.0, 0.5, 0.5],
        cpu=[1e-6, 1e6, 1.0],
        link_user=[0, 0, 1, 1, 2],
        link_server=[0, 1, 0, 1, 1],
        gain=[1e-12, 1e15, 1e15, 1e-12, 1.0],
        params=CANONICAL,
        local_cpu=[0.0, 1e-6, 0.0, 1e6],
    )
    single = Scenario.from_links([0.3, 1.7], [1.0], [0, 1], [0, 0], [1e9, 1e8], CANONICAL, local_cpu=[1.0, 0.0])
    return collate([edges, single])


@pytest.mark.parametrize("feature_set", ["regime", "minimal"])
def test_features_finite_and_bounded_on_extreme_inputs(feature_set):
    batch = extreme_batch()
    for block in features(batch, link_graph(batch), feature_set):
        assert torch.isfinite(block).all()
        assert block.abs().max() <= max(LOG_BOUND, COUNT_BOUND)
    user = features(batch, link_graph(batch), feature_set).user
    assert user.shape == (feature_sizes(feature_set)[0], 6)


# --- the network --------------------------------------------------------------------------


def mixed_batch():
    generator = torch.Generator().manual_seed(1)
    return [
        random_cell(7, 3, generator, 1.0),
        random_cell(5, 4, generator, 0.5, 0.6),
        random_cell(3, 1, generator),
        random_cell(9, 5, generator, 0.3, 0.3),
    ]


@pytest.mark.parametrize("config", CONFIGS, ids=str)
def test_output_shapes_on_a_multi_scenario_batch(config):
    batch = collate(mixed_batch())
    out = model(config)(batch)
    assert isinstance(out, LinkOutputs)
    for scores in out[:3]:
        assert scores.shape == (batch.num_links,) and scores.dtype == torch.float32
    assert out.local.shape == (batch.num_users,)
    assert all(torch.isfinite(t).all() for t in out)


@pytest.mark.parametrize("config", CONFIGS, ids=str)
def test_batched_forward_equals_each_scenario_alone(config):
    scenarios = mixed_batch()
    batch = collate(scenarios)
    net = model(config)
    with torch.no_grad():
        together = net(batch)
        for index, scenario in enumerate(scenarios):
            alone = net(scenario.as_batch())
            e0, e1 = int(batch.link_offsets[index]), int(batch.link_offsets[index + 1])
            u0, u1 = int(batch.user_offsets[index]), int(batch.user_offsets[index + 1])
            for name in ("offload", "power", "cpu"):
                torch.testing.assert_close(getattr(together, name)[e0:e1], getattr(alone, name), atol=1e-5, rtol=1e-5)
            torch.testing.assert_close(together.local[u0:u1], alone.local, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("config", CONFIGS, ids=str)
def test_permuting_users_and_servers_permutes_the_outputs(config):
    generator = torch.Generator().manual_seed(5)
    base = random_cell(8, 4, generator, 0.6, 0.5)
    user_order, server_order = torch.randperm(8, generator=generator), torch.randperm(4, generator=generator)
    # Old user i becomes user_order[i]; the links are re-sorted by from_links.
    moved = Scenario.from_links(
        torch.empty(8, dtype=torch.float64).index_copy_(0, user_order, base.task_size),
        torch.empty(4, dtype=torch.float64).index_copy_(0, server_order, base.cpu),
        user_order[base.link_user],
        server_order[base.link_server],
        base.gain,
        CANONICAL,
        torch.empty(8, dtype=torch.float64).index_copy_(0, user_order, base.local_cpu),
    )
    net = model(config)
    with torch.no_grad():
        before, after = net(base.as_batch()), net(moved.as_batch())
    position = {(u, s): e for e, (u, s) in enumerate(zip(moved.link_user.tolist(), moved.link_server.tolist()))}
    where = torch.tensor(
        [
            position[(int(user_order[u]), int(server_order[s]))]
            for u, s in zip(base.link_user.tolist(), base.link_server.tolist())
        ]
    )
    for name in ("offload", "power", "cpu"):
        torch.testing.assert_close(getattr(after, name)[where], getattr(before, name), atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(after.local[user_order], before.local, atol=1e-5, rtol=1e-5)


def test_scores_depend_on_the_link():
    # Two servers equal in every node feature; only the links' SNRs differ, so the user's two
    # offload scores must differ (the head sees the link, not just the two node states).
    batch = Scenario.from_links(
        [1.0, 1.0], [1.0, 1.0], [0, 0, 1, 1], [0, 1, 0, 1], [1e3, 1e6, 1e6, 1e3], CANONICAL
    ).as_batch()
    with torch.no_grad():
        out = model()(batch)
    assert abs(out.offload[0] - out.offload[1]) > 1e-6


@pytest.mark.parametrize("config", CONFIGS, ids=str)
def test_extreme_inputs_give_finite_outputs_and_gradients(config):
    net = model(config).train()
    out = net(extreme_batch())
    assert all(torch.isfinite(t).all() for t in out)
    (out.offload.square().sum() + out.power.sum() + out.cpu.sum() + out.local.sum()).backward()
    grads = [p.grad for p in net.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    assert any(g.abs().sum() > 0 for g in grads)


def test_gradients_match_finite_differences_in_float64():
    batch = collate(mixed_batch()[:2])
    net = model(LOGNNConfig(link_messages=True)).double()
    generator = torch.Generator().manual_seed(0)
    directions = {
        name: torch.randn(p.shape, generator=generator, dtype=torch.float64) for name, p in net.named_parameters()
    }
    weights = [torch.randn(t.shape[0], generator=generator, dtype=torch.float64) for t in net(batch)]

    def loss():
        return sum((t * w).sum() for t, w in zip(net(batch), weights))

    loss().backward()
    analytic = sum((p.grad * directions[name]).sum() for name, p in net.named_parameters())
    with torch.no_grad():
        for name, p in net.named_parameters():
            p += 1e-6 * directions[name]
        up = loss()
        for name, p in net.named_parameters():
            p -= 2e-6 * directions[name]
        down = loss()
    assert float(analytic) == pytest.approx(float(up - down) / 2e-6, rel=1e-5)


@pytest.mark.parametrize("config", [*CONFIGS, LOGNNConfig(hidden=8, head_hidden=4, negative_slope=0.1)], ids=str)
def test_config_round_trip_rebuilds_an_identical_model(config):
    stored = config.to_dict()
    assert LOGNNConfig.from_dict({**stored, "from_a_later_version": 1}) == config
    original = model(config, seed=1)
    rebuilt = LOGNN(LOGNNConfig.from_dict(stored)).eval()
    rebuilt.load_state_dict(original.state_dict(), strict=True)
    batch = collate(mixed_batch())
    with torch.no_grad():
        for a, b in zip(original(batch), rebuilt(batch)):
            assert torch.equal(a, b)


def test_config_rejects_unknown_feature_sets_and_sizes():
    with pytest.raises(ValueError):
        LOGNNConfig(features="gain")
    with pytest.raises(ValueError):
        LOGNNConfig(hidden=0)
    with pytest.raises(ValueError):
        LOGNNConfig(layers=0)


def test_float64_batch_and_float32_batch_agree():
    batch = collate(mixed_batch())
    net = model()
    with torch.no_grad():
        for a, b in zip(net(batch), net(batch.to(torch.float32))):
            torch.testing.assert_close(a, b, atol=1e-4, rtol=1e-4)


@pytest.mark.parametrize("link_messages", [False, True])
def test_attention_round_matches_a_plain_loop_softmax(link_messages):
    from service.core.model import BipartiteAttention

    generator = torch.Generator().manual_seed(2)
    scenario = random_cell(4, 3, generator, 0.7)
    batch = scenario.as_batch()
    graph = link_graph(batch)
    users, links, hidden, width = 4, batch.num_links, 8, 5
    torch.manual_seed(0)
    attention = BipartiteAttention(hidden, width, 0.2, link_messages).double()
    nodes = torch.randn(users + 3, hidden, generator=generator, dtype=torch.float64)
    link = torch.randn(links, width, generator=generator, dtype=torch.float64)
    user_side, server_side = (torch.randn(links, generator=generator, dtype=torch.float64) for _ in range(2))
    block_logits = torch.cat([user_side, server_side[graph.by_server]])
    extra = torch.ones(users + 3, 2, dtype=torch.float64)
    extra[:users, 1] = 0.0
    with torch.no_grad():
        got = attention(nodes, extra, link if link_messages else None, block_logits, graph)
        target_term, source_term = attention.score.weight
        expected = []
        for t in range(users + 3):
            entries = [
                (users + int(batch.link_server[e]), e, user_side[e])
                if t < users
                else (int(batch.link_user[e]), e, server_side[e])
                for e in range(links)
                if (int(batch.link_user[e]) if t < users else users + int(batch.link_server[e])) == t
            ]
            logits = [
                float(target_term @ nodes[t] + source_term @ nodes[n] + extra_logit) for n, _, extra_logit in entries
            ]
            weights = [math.exp(min(max(x if x > 0 else 0.2 * x, -30.0), 30.0)) for x in logits]
            pooled = torch.zeros(hidden + (width if link_messages else 0), dtype=torch.float64)
            for (n, e, _), w in zip(entries, weights):
                message = torch.cat([nodes[n], link[e]]) if link_messages else nodes[n]
                pooled += w / sum(weights) * message
            update = attention.update(torch.cat([nodes[t], pooled, extra[t, 1:]]))
            expected.append(attention.norm(nodes[t] + update))
    torch.testing.assert_close(got, torch.stack(expected))
