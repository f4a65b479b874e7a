"""The compiled refine search against its Python oracle (association_search.Search, the local
search's own pricing and moves), its time budget on a fake clock, and lognn-refine's promise:
never worse than its start."""

from __future__ import annotations

import random

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import service.solvers.compiled_search as compiled_search
from service.core.evaluation import check
from service.core.model import LOGNN, LOGNNConfig
from service.core.postprocess import allocate
from service.core.problem import Scenario, allocation_from_choice, normalise
from service.solvers.association_search import CanonicalCell, Search
from service.solvers.compiled_search import MORE_WORK, AssociationSearch
from service.solvers.local_search import choice_from_servers, choice_of
from service.solvers.refine import canonical_choice, refine

PROPERTY = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@st.composite
def cells(draw) -> Scenario:
    """A small random cell: 1-9 users, 1-4 servers, some pairs unlinked, some users with a local
    CPU (every user keeps a link or a local CPU), gains from interference- to noise-limited."""
    rng = random.Random(draw(st.integers(0, 2**32 - 1)))
    users, servers = rng.randint(1, 9), rng.randint(1, 4)
    gain_scale = rng.choice([1.0, 1e-6, 1e-9])
    local = [rng.uniform(0.05, 1.0) if rng.random() < 0.3 else 0.0 for _ in range(users)]
    links = []
    for user in range(users):
        linked = [server for server in range(servers) if rng.random() < 0.7]
        if not linked and local[user] == 0.0:
            linked = [rng.randrange(servers)]
        links += [(user, server, rng.uniform(0.01, 1.0) * gain_scale) for server in linked]
    link_user, link_server, gain = zip(*links, strict=True) if links else ((), (), ())
    return Scenario.from_links(
        [rng.uniform(0.05, 1.0) for _ in range(users)],
        [rng.uniform(0.05, 1.0) for _ in range(servers)],
        link_user,
        link_server,
        gain,
        local_cpu=local,
    )


@pytest.fixture(scope="module")
def model() -> LOGNN:
    torch.manual_seed(0)
    return LOGNN(LOGNNConfig()).eval()


def network_answer(model: LOGNN, scenario: Scenario):
    batch = scenario.as_batch()
    with torch.no_grad():
        return allocate(model, batch).scenario(batch, 0)


def mean_delay(scenario: Scenario, allocation) -> float:
    measurement = check(scenario, allocation)
    assert measurement.servable, measurement.problems
    return measurement.mean_delay


@PROPERTY
@given(cells(), st.sampled_from([None, 0.0, 0.05]))
def test_refine_never_returns_worse_than_its_start(model, scenario, budget):
    start = mean_delay(scenario, network_answer(model, scenario))
    assert mean_delay(scenario, refine(model, scenario, time_budget_s=budget)) <= start


@PROPERTY
@given(cells(), st.integers(0, 2**32 - 1))
def test_refine_never_returns_worse_than_a_warm_start(model, scenario, seed):
    rng = random.Random(seed)
    warm = torch.tensor([rng.randrange(-1, scenario.num_servers) for _ in range(scenario.num_users)])
    # The warm start as an answer: its association (repaired where it names no option), at full power.
    started = allocation_from_choice(scenario.as_batch(), choice_from_servers(scenario, warm))
    refined = refine(model, scenario, time_budget_s=None, warm_start=warm)
    assert mean_delay(scenario, refined) <= mean_delay(scenario, started)


def oracle_search(scenario: Scenario, choice: torch.Tensor) -> tuple[Search, float]:
    """The Python search state of ``choice`` (scenario links or LOCAL), and its objective."""
    canonical, scale = normalise(scenario.as_batch())
    cell = CanonicalCell.from_canonical(canonical)
    association = cell.association(canonical_choice(canonical, scale, choice), canonical.link_server)
    search = Search(cell, association)
    return search, search.objective()


@PROPERTY
@given(cells())
def test_compiled_pricing_equals_the_python_oracle_and_ends_at_its_local_optimum(model, scenario):
    canonical, scale = normalise(scenario.as_batch())
    start = canonical_choice(canonical, scale, choice_of(scenario, network_answer(model, scenario)))
    search = AssociationSearch(canonical, start)
    _, expected = oracle_search(scenario, choice_of(scenario, search.allocation(scale)))
    assert search.objective() == pytest.approx(expected, rel=1e-9)
    assert search.run()
    # After the moves its cached figures still price the association as a fresh oracle does...
    final = choice_of(scenario, search.allocation(scale))
    oracle, expected = oracle_search(scenario, final)
    assert search.objective() == pytest.approx(expected, rel=1e-9)
    # ...and the oracle finds no improving move or swap from there (beyond float noise).
    threshold = -1e-7 * abs(expected)
    assert oracle.best_moves(threshold) == [] and oracle.best_swaps(threshold) == []


def test_the_search_starts_no_call_that_would_overrun_its_deadline(monkeypatch):
    # A fake clock: every kernel call takes one second, reading the clock takes none.
    now = [0.0]

    def one_second_of_work(cell, state, work_limit):
        now[0] += 1.0
        return MORE_WORK

    monkeypatch.setattr(compiled_search, "_search", one_second_of_work)
    scenario = Scenario.from_dense([0.5, 0.7], [1.0], [[0.5], [0.9]])
    canonical, _ = normalise(scenario.as_batch())
    search = AssociationSearch(canonical, torch.zeros(2, dtype=torch.int64))
    # Calls at 0, 1, 2, 3: the next, at 4, would end at 5, past 5.5 - 1 of reserve.
    assert not search.run(deadline=5.5, reserve_s=1.0, clock=lambda: now[0])
    assert now[0] == 4.0


def test_refine_keeps_its_budget_on_a_fake_clock(model, monkeypatch):
    # Each kernel call and each network pass take 10 ms of the fake clock; with a budget of
    # 50 ms the search stops before a call that would end past it.
    now = [0.0]
    real_search = compiled_search._search

    def timed_search(cell, state, work_limit):
        now[0] += 0.010
        return real_search(cell, state, 1)

    monkeypatch.setattr(compiled_search, "_search", timed_search)
    generator = torch.Generator().manual_seed(3)
    scenario = Scenario.from_dense(
        torch.rand(30, generator=generator, dtype=torch.float64) + 0.05,
        torch.rand(6, generator=generator, dtype=torch.float64) + 0.05,
        torch.rand(30, 6, generator=generator, dtype=torch.float64),
    )
    allocation = refine(model, scenario, time_budget_s=0.05, clock=lambda: now[0])
    assert now[0] <= 0.05 + 1e-12
    assert mean_delay(scenario, allocation) <= mean_delay(scenario, network_answer(model, scenario))
