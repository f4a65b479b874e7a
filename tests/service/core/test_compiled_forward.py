"""The compiled forward pass against the torch model, the one definition of LOGNN.

Tolerances. Both run the same float32 network on the same features; they differ only in
float32 rounding (libm's logf/expf against torch's vectorised ones, and summation order in
the matrix products). Features agree to FEATURE_ATOL (they are O(1): a few float32 ulps).
Raw scores are compared per head with an absolute tolerance, SCORE_ATOL, set at 4x the
float32 noise of torch itself: on these cells torch's float32 network is up to 3.7e-4
(offload), 7.8e-6 (power), 2.4e-5 (cpu) and 8.9e-6 (local) from the same network run in
float64, and the engine is within the same order of that float64 reference (5e-4, 7.6e-6,
3.2e-5, 1.4e-5). The trained offload logits reach 1e3 with larger internal cancellations,
so their noise floor is the largest; a per-element relative bound would say nothing about
scores near 0. What the service answers is then held to the issue's bound:
``decide`` with the engine gives the same association, and each scenario's mean delay (the
objective) within 1e-6 relative, as ``decide`` with the torch model. Each user's own delay
moves with the float32 power scores (p_max sigmoid(score)) and is held to USER_DELAY_RTOL:
on these cells the engine is within 6e-6 of torch per user and 3e-8 per scenario, the same
order as torch's float32 network from the same network in float64 (3.5e-6 and 5e-8), so
float32 itself, not the engine, sets that bound.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import pytest
import torch

from model_store import SHIPPED_ROOT
from service.core.compiled_forward import CompiledForward, supports
from service.core.data.families import FAMILIES
from service.core.model import LOGNN, LOGNNConfig, features, link_graph
from service.core.postprocess import decide, link_scores
from service.core.problem import Batch, Params, Scenario, collate, normalise, user_delays
from service.infra.storage import open_store

FEATURE_ATOL = 2e-6
SCORE_ATOL = {"offload": 2e-3, "power": 5e-5, "cpu": 1e-4, "local": 5e-5}
DELAY_RTOL = 1e-6
USER_DELAY_RTOL = 2e-5
NAMES = sorted(FAMILIES)


def shipped_or_seeded() -> LOGNN:
    """The shipped active model (trained weights give realistic score scales), or a seeded
    random one of the shipped config in a checkout without one."""
    store = open_store(SHIPPED_ROOT)
    version = store.active_version() or (store.version_ids() or [None])[-1]
    if version is not None:
        model = store.load(version).model
        assert isinstance(model, LOGNN)
        return model.eval()
    torch.manual_seed(0)
    return LOGNN(LOGNNConfig()).eval()


@pytest.fixture(scope="module")
def shipped() -> tuple[LOGNN, CompiledForward]:
    model = shipped_or_seeded()
    return model, CompiledForward(model)


def seeded(config: LOGNNConfig, seed: int = 0) -> LOGNN:
    torch.manual_seed(seed)
    return LOGNN(config).eval()


def family_cells(name: str, seed: int = 0) -> list[Scenario]:
    """Two small cells of family ``name``: its own smallest size, and 12 users on 4 servers."""
    family, generator = FAMILIES[name], torch.Generator().manual_seed(seed)
    sizes = family.sizes
    return [
        family(generator, num_servers=sizes.min_servers, num_users=max(2, 2 * sizes.min_servers)),
        family(generator, num_servers=4, num_users=12),
    ]


def assert_scores_close(engine: CompiledForward, model: LOGNN, canonical: Batch) -> None:
    with torch.inference_mode():
        expected = link_scores(model, canonical)
    got = engine.scores(canonical)
    for name, mine, theirs in zip(expected._fields, got, expected):
        assert mine.dtype == torch.float64 and mine.shape == theirs.shape, name
        torch.testing.assert_close(mine, theirs, rtol=0, atol=SCORE_ATOL[name], msg=name)


def assert_features_close(engine: CompiledForward, model: LOGNN, canonical: Batch) -> None:
    batch = canonical.to(torch.float32)
    expected = features(batch, link_graph(batch), model.config.features)
    user, server, link = engine.features(canonical)
    for name, mine, theirs in (("user", user, expected.user.T), ("server", server, expected.server.T)):
        torch.testing.assert_close(torch.from_numpy(mine), theirs, rtol=0, atol=FEATURE_ATOL, msg=name)
    torch.testing.assert_close(torch.from_numpy(link), expected.link, rtol=0, atol=FEATURE_ATOL)


def assert_same_decision(engine: CompiledForward, model: LOGNN, batch: Batch) -> None:
    """``decide`` through the engine and through the model: the same association (the same
    one-hot offload), the same objective per scenario, each user's delay within float32 noise."""
    mine, theirs = decide(engine, batch), decide(model, batch)
    assert mine.source == theirs.source
    torch.testing.assert_close(mine.allocation.offload, theirs.allocation.offload, rtol=0, atol=0)
    torch.testing.assert_close(mine.allocation.local_offload, theirs.allocation.local_offload, rtol=0, atol=0)
    my_delays, their_delays = user_delays(batch, mine.allocation), user_delays(batch, theirs.allocation)
    torch.testing.assert_close(my_delays.mean(), their_delays.mean(), rtol=DELAY_RTOL, atol=0)
    torch.testing.assert_close(my_delays.per_user, their_delays.per_user, rtol=USER_DELAY_RTOL, atol=0)


@pytest.mark.parametrize("name", NAMES)
def test_every_family_matches_the_torch_model(name, shipped):
    model, engine = shipped
    for cell in family_cells(name):
        batch = cell.as_batch()
        canonical, _ = normalise(batch)
        assert_features_close(engine, model, canonical)
        assert_scores_close(engine, model, canonical)
        assert_same_decision(engine, model, batch)


def test_a_batch_of_cells_of_different_sizes_matches_and_equals_each_cell_alone(shipped):
    model, engine = shipped
    cells = [family_cells(name, seed=1)[index % 2] for index, name in enumerate(NAMES)]
    batch = collate(cells)
    canonical, _ = normalise(batch)
    assert_features_close(engine, model, canonical)
    assert_scores_close(engine, model, canonical)
    assert_same_decision(engine, model, batch)
    # Every feature is per node, link or scenario, so a cell scores alike alone or batched.
    together = engine.scores(canonical)
    for index in range(len(cells)):
        alone = engine.scores(normalise(cells[index].as_batch())[0])
        e0, e1 = int(batch.link_offsets[index]), int(batch.link_offsets[index + 1])
        u0, u1 = int(batch.user_offsets[index]), int(batch.user_offsets[index + 1])
        for name, part, whole in zip(alone._fields, alone, together):
            expected = whole[u0:u1] if name == "local" else whole[e0:e1]
            torch.testing.assert_close(part, expected, rtol=1e-6, atol=1e-6, msg=name)


def test_the_torch_layers_of_big_batches_give_the_same_scores(shipped):
    model, _ = shipped
    engine = CompiledForward(model, torch_layers_from=0)  # every batch takes the big batches' way
    cells = [family_cells(name, seed=2)[1] for name in NAMES]
    canonical, _ = normalise(collate(cells))
    assert_scores_close(engine, model, canonical)
    assert_same_decision(engine, model, collate(cells))


@pytest.mark.parametrize(
    "config",
    [LOGNNConfig(features="minimal", layers=1), LOGNNConfig(layers=3, hidden=16, head_hidden=8, negative_slope=0.1)],
    ids=["minimal", "wider"],
)
def test_other_supported_configs_match(config):
    model = seeded(config)
    generator = torch.Generator().manual_seed(5)
    cells = [FAMILIES[name](generator, num_servers=3, num_users=9) for name in ("paper", "sparse", "pathloss")]
    canonical, _ = normalise(collate(cells))
    for engine in (CompiledForward(model), CompiledForward(model, torch_layers_from=0)):
        assert_features_close(engine, model, canonical)
        assert_scores_close(engine, model, canonical)


def test_one_engine_answers_several_threads_at_once(shipped):
    engine = shipped[1]
    cells = [family_cells(name, seed=3)[1] for name in NAMES]
    alone = [engine.scores(normalise(cell.as_batch())[0]) for cell in cells]
    with ThreadPoolExecutor(4) as pool:
        together = list(pool.map(lambda cell: engine.scores(normalise(cell.as_batch())[0]), cells * 3))
    for index, scores in enumerate(together):
        for mine, theirs in zip(scores, alone[index % len(cells)]):
            assert torch.equal(mine, theirs)


def test_link_messages_are_not_supported_and_refused():
    assert supports(LOGNNConfig()) and supports(LOGNNConfig(features="minimal"))
    unsupported = LOGNNConfig(link_messages=True)
    assert not supports(unsupported)
    with pytest.raises(ValueError, match="does not cover"):
        CompiledForward(seeded(unsupported))


CANONICAL = Params(bandwidth=1.0, noise_power=1.0, cycles_per_bit=1.0, p_max=1.0)


@pytest.mark.parametrize(
    "cell",
    [
        # a single link
        Scenario.from_links([1.0], [1.0], [0], [0], [2.0], CANONICAL),
        # a user without links (local CPU only) between users without a local CPU
        Scenario.from_links(
            [1.0, 0.5, 2.0], [1.0, 3.0], [0, 2, 2], [1, 0, 1], [5.0, 0.1, 30.0], CANONICAL, [0.0, 0.7, 0.0]
        ),
        # a server without links, users with and without a local CPU, extreme SNRs
        Scenario.from_links([1.0, 1.0], [1.0, 0.2, 9.0], [0, 1], [0, 2], [1e-12, 1e15], CANONICAL, [0.5, 0.0]),
        # no links at all: every user computes locally
        Scenario.from_links([1.0, 2.0], [1.0], [], [], [], CANONICAL, [0.5, 2.0]),
    ],
    ids=["single-link", "linkless-user", "linkless-server", "no-links"],
)
def test_the_engine_takes_every_cell_the_model_takes(cell, shipped):
    model, engine = shipped
    batch = cell.as_batch()
    canonical, _ = normalise(batch)
    assert_features_close(engine, model, canonical)
    assert_scores_close(engine, model, canonical)
    assert_same_decision(engine, model, batch)
