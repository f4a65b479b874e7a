"""Tests of the scenario families: reproducibility, validity, the regimes each one covers."""

from __future__ import annotations

import math
import statistics
import time

import pytest
import torch

from service.core.data import (
    DEFAULT_WEIGHTS,
    FAMILIES,
    REFERENCE_COUNT,
    HotspotLayout,
    Mixture,
    NeighbourLinks,
    UniformLayout,
    describe,
    reference_set,
)
from service.core.data.families import power_law_gain
from service.core.data.radio import (
    UMA,
    UMI,
    breakpoint_m,
    free_space_loss_db,
    los_loss_db,
    los_probability,
    nlos_loss_db,
    thermal_noise_w,
)
from service.core.problem.types import Params, Scenario

torch.set_num_threads(1)

NAMES = sorted(FAMILIES)
SPARSE = ("sparse", "large_sparse")


@pytest.fixture(scope="module")
def references() -> dict[str, list[Scenario]]:
    return {name: reference_set(name) for name in NAMES}


def stats_of(cells: list[Scenario]) -> list[dict]:
    return [describe(cell) for cell in cells]


def same(a: Scenario, b: Scenario) -> bool:
    tensors = ("task_size", "cpu", "link_user", "link_server", "gain", "local_cpu")
    return a.params == b.params and all(
        getattr(a, t).shape == getattr(b, t).shape and torch.equal(getattr(a, t), getattr(b, t)) for t in tensors
    )


def is_si(cell: Scenario) -> bool:
    return cell.params != Params()


# Reproducibility and validity -------------------------------------------------------------


@pytest.mark.parametrize("name", NAMES)
def test_same_seed_same_cell_and_other_seed_another(name):
    family = FAMILIES[name]
    draw = [family(torch.Generator().manual_seed(seed)) for seed in (7, 7, 8)]
    assert same(draw[0], draw[1])
    assert not same(draw[0], draw[2])


@pytest.mark.parametrize("name", NAMES)
def test_reference_set_is_fixed_and_spans_the_size_range(name, references):
    cells = references[name]
    again = reference_set(FAMILIES[name])
    assert len(cells) == REFERENCE_COUNT and all(same(a, b) for a, b in zip(cells, again))
    sizes = FAMILIES[name].sizes
    servers = [cell.num_servers for cell in cells]
    assert min(servers) == sizes.min_servers and max(servers) == sizes.max_servers
    assert not same(cells[0], reference_set(name, seed=1)[0])


@pytest.mark.parametrize("name", NAMES)
def test_cells_are_valid_scenarios(name, references):
    for cell in references[name]:
        cell.check()
        assert cell.gain.dtype == cell.task_size.dtype == cell.cpu.dtype == torch.float64
        assert cell.link_user.dtype == torch.int64
        linked = torch.zeros(cell.num_users, dtype=torch.bool)
        linked[cell.link_user] = True
        assert bool((linked | (cell.local_cpu > 0)).all())
        assert bool((cell.task_size > 0).all() and (cell.cpu > 0).all() and (cell.local_cpu >= 0).all())
        assert all(math.isfinite(v) for v in (cell.params.noise_power, cell.params.bandwidth))


@pytest.mark.parametrize("name", NAMES)
def test_sizes_come_from_the_family_range(name):
    family, generator = FAMILIES[name], torch.Generator().manual_seed(3)
    for _ in range(10):
        cell = family(generator)
        assert family.sizes.min_servers <= cell.num_servers <= family.sizes.max_servers
    fixed = family(generator, num_servers=5, num_users=7)
    assert (fixed.num_servers, fixed.num_users) == (5, 7)


# What each family covers -------------------------------------------------------------------


def test_paper_draw_is_the_papers_distribution(references):
    cells = references["paper"]
    ratios = {cell.num_users / cell.num_servers for cell in cells}
    assert ratios == {2.0, 3.0}
    for cell in cells:
        assert cell.params == Params() and cell.num_links == cell.num_users * cell.num_servers
        for values in (cell.task_size, cell.cpu, cell.gain):
            assert bool((values > 0).all() and (values <= 1).all())
    snr_db = 10 * torch.log10(torch.cat([cell.gain for cell in cells]) / 1e-9)
    # h ~ U(0, 1) with sigma2 = 1e-9: 99% of links have h >= 0.01, an SNR of 1e7 (70 dB) or more.
    assert float(torch.quantile(snr_db, 0.01)) >= 60.0


def test_pathloss_covers_noise_and_interference_regimes(references):
    stats = stats_of(references["pathloss"])
    medians = [s["snr_db_p50"] for s in stats]
    assert min(medians) < 0 and max(medians) > 30
    assert max(s["spread_db_max"] for s in stats) >= 30
    generator = torch.Generator().manual_seed(5)
    regimes = {describe(FAMILIES["pathloss"](generator, num_servers=8))["regime"] for _ in range(60)}
    assert {"noise-limited", "interference-limited"} <= regimes


def test_pathloss_cells_are_in_si_units(references):
    # Thermal noise is -174 dBm/Hz plus a 5 to 9 dB noise figure: 4e-21 x 10^(0.5..0.9) W/Hz.
    kt = 10 ** (-174 / 10) / 1000
    for cell in references["pathloss"]:
        p = cell.params
        assert 1e5 <= p.bandwidth <= 2e7 and 0.05 <= p.p_max <= 1 and 100 <= p.cycles_per_bit <= 2000
        assert kt * 10**0.5 <= p.noise_power / p.bandwidth <= kt * 10**0.9
        assert bool((cell.task_size >= 1e4).all() and (cell.task_size <= 1e7).all())
        assert bool((cell.cpu >= 1e9).all() and (cell.cpu <= 5e10).all())
        assert bool((cell.gain < 1).all())


@pytest.mark.parametrize("name", SPARSE)
def test_sparse_families_bound_links_per_user(name, references):
    bound = {"sparse": 16, "large_sparse": 16}[name]
    stats = stats_of(references[name])
    assert all(s["links_per_user_max"] <= bound for s in stats)
    assert all(s["link_density"] < 1 for s, cell in zip(stats, references[name]) if cell.num_servers > bound)
    assert statistics.mean(s["link_density"] for s in stats) < 0.6


def test_large_sparse_keeps_links_near_ten_thousand(references):
    cells = references["large_sparse"]
    assert all(100 <= cell.num_servers <= 300 and 3 <= cell.num_users / cell.num_servers <= 5 for cell in cells)
    assert all(2_000 <= cell.num_links <= 30_000 for cell in cells)


def test_neighbour_rule_nearest_k_keeps_the_best_link():
    # k = 1 nearest would list server 0, but server 2 is far stronger: it replaces server 0.
    rule = NeighbourLinks(radius_probability=0.0, nearest=(1, 1), max_links=1, candidates=3)
    distance = torch.tensor([[1.0, 2.0, 3.0]], dtype=torch.float64)
    keep = rule.select(distance, torch.tensor([[0.1, 0.2, 5.0]], dtype=torch.float64), 1.0, torch.Generator())
    assert keep.tolist() == [[False, False, True]]


def test_neighbour_rule_radius_adds_the_best_link_when_there_is_room():
    # Radius 1.5 x spacing 1 m covers server 0 only; the best (server 2) is added, server 1 stays out.
    rule = NeighbourLinks(radius_probability=1.0, radius_spacings=(1.5, 1.5), nearest=(1, 1), max_links=2, candidates=3)
    distance = torch.tensor([[1.0, 2.0, 3.0], [1.0, 2.0, 3.0]], dtype=torch.float64)
    gain = torch.tensor([[0.1, 0.5, 1.0], [1.0, 0.5, 0.1]], dtype=torch.float64)
    assert rule.select(distance, gain, 1.0, torch.Generator()).tolist() == [[True, False, True], [True, False, False]]


def mean_nearest_neighbour(points: torch.Tensor, side: float) -> float:
    distance = torch.cdist(points, points)
    distance.fill_diagonal_(math.inf)
    return float(distance.min(dim=1).values.mean()) / side


def test_hotspot_users_are_more_clustered_than_uniform():
    generator = torch.Generator().manual_seed(11)
    hot = [mean_nearest_neighbour(HotspotLayout().place(200, 10, 1000.0, generator)[0], 1000.0) for _ in range(20)]
    flat = [mean_nearest_neighbour(UniformLayout().place(200, 10, 1000.0, generator)[0], 1000.0) for _ in range(20)]
    assert statistics.mean(hot) < 0.7 * statistics.mean(flat)
    users, servers = HotspotLayout().place(200, 10, 1000.0, generator)
    assert bool(((users >= 0) & (users <= 1000)).all() and ((servers >= 0) & (servers <= 1000)).all())


def test_hetero_cpu_spans_two_to_three_decades_on_both_bases(references):
    cells = references["hetero_cpu"]
    for s in stats_of(cells):
        assert 2 - 1e-9 <= s["cpu_decades"] <= 3 + 1e-9
    assert {is_si(cell) for cell in cells} == {True, False}


def log10_spread(values: torch.Tensor) -> float:
    return float(torch.log10(values.max() / values.min()))


def test_cpu_decades_draws_paper_cells_with_cpus_over_three_decades(references):
    cells = references["cpu_decades"]
    assert {(cell.num_users, cell.num_servers) for cell in cells} == {(45, 15)}
    cpus = torch.cat([cell.cpu for cell in cells])
    assert bool((cpus >= 0.01).all() and (cpus <= 10).all())
    # 15 log-uniform draws over 3 decades: the expected spread is 3 x 14/16 = 2.6 decades.
    assert statistics.mean(log10_spread(cell.cpu) for cell in cells) > 2.2
    for cell in cells:
        assert cell.params == Params() and cell.num_links == cell.num_users * cell.num_servers
        assert bool((cell.task_size <= 1).all() and (cell.gain <= 1).all())


def test_cpu_decades_is_scale_free_each_decade_as_likely():
    # Log-uniform CPUs look the same at every scale: each decade holds a third of the servers.
    generator = torch.Generator().manual_seed(9)
    cpus = torch.cat([FAMILIES["cpu_decades"](generator).cpu for _ in range(200)])
    decade = torch.floor(torch.log10(cpus)).long() + 2
    shares = torch.bincount(decade, minlength=3)[:3].double() / cpus.numel()
    assert shares.tolist() == pytest.approx([1 / 3] * 3, abs=0.03)


def test_pathloss_alpha_gains_are_d_cubed_with_a_mean_of_one_half(references):
    cells = references["pathloss_alpha"]
    for cell in cells:
        assert cell.params == Params() and cell.num_links == cell.num_users * cell.num_servers
        assert float(cell.gain.mean()) == pytest.approx(0.5, rel=1e-9)
        assert bool((cell.task_size <= 1).all() and (cell.cpu <= 1).all())
    # d^-3 over a sqrt(M)-wide square: a user hears its servers tens of dB apart, unlike the paper draw.
    spread = [log10_spread(cell.gain.reshape(cell.num_users, -1)[0]) for cell in cells if cell.num_servers >= 10]
    assert min(spread) > 2
    assert {cell.num_users / cell.num_servers for cell in cells} <= {2.0, 3.0}


def test_power_law_gain_is_d_to_the_minus_alpha_and_unit_free():
    distance = torch.tensor([[1.0, 2.0], [4.0, 0.5]], dtype=torch.float64)
    plain = power_law_gain(distance, 3.0, 0.0, 0.5, torch.Generator().manual_seed(1))
    expected = distance.pow(-3.0)
    assert torch.allclose(plain, expected * 0.5 / expected.mean())
    # The same geometry in metres instead of spacings, with the same shadowing draws: the same gains.
    shadowed = power_law_gain(distance, 3.0, 8.0, 0.5, torch.Generator().manual_seed(2))
    in_metres = power_law_gain(1000 * distance, 3.0, 8.0, 0.5, torch.Generator().manual_seed(2))
    assert torch.allclose(shadowed, in_metres, rtol=1e-12)
    assert not torch.allclose(shadowed, plain)


def test_pathloss_alpha_statistics_do_not_depend_on_the_cell_size():
    # The square grows as sqrt(M), so the spread a user hears between its two nearest servers
    # (10 log10 of their gain ratio, shadowing included) has the same distribution at any M.
    generator = torch.Generator().manual_seed(4)

    def nearest_two_gap_db(servers: int) -> float:
        gaps = []
        for _ in range(40):
            cell = FAMILIES["pathloss_alpha"](generator, num_servers=servers)
            top = torch.topk(cell.gain.reshape(cell.num_users, servers), 2, dim=1).values
            gaps.append(10 * torch.log10(top[:, 0] / top[:, 1]))
        return float(torch.cat(gaps).median())

    small, large = nearest_two_gap_db(6), nearest_two_gap_db(36)
    assert small == pytest.approx(large, rel=0.2)


def test_paper_large_is_the_paper_draw_beyond_the_training_sizes(references):
    cells = references["paper_large"]
    assert min(cell.num_servers for cell in cells) == 60
    trained = max(FAMILIES[name].sizes.max_servers for name in ("paper", "hetero_cpu", "overload"))
    assert max(cell.num_servers for cell in cells) > trained
    small = references["paper"]
    for values in ("task_size", "cpu", "gain"):
        large_values = torch.cat([getattr(cell, values) for cell in cells])
        small_values = torch.cat([getattr(cell, values) for cell in small])
        assert bool((large_values > 0).all() and (large_values <= 1).all())
        # The same U(0, 1) marginals as the paper family at small M: only the size differs.
        assert float(large_values.mean()) == pytest.approx(float(small_values.mean()), abs=0.05)
    assert {cell.num_users / cell.num_servers for cell in cells} == {2.0, 3.0}


def test_every_family_is_in_the_training_mixture():
    assert set(DEFAULT_WEIGHTS) == set(FAMILIES) and all(weight > 0 for weight in DEFAULT_WEIGHTS.values())


def test_overload_reaches_eight_users_per_server_and_more(references):
    ratios = [cell.num_users / cell.num_servers for cell in references["overload"]]
    assert min(ratios) >= 3.5 and max(ratios) >= 8


def test_registry_sizes_span_one_to_hundreds_of_servers(references):
    assert min(f.sizes.min_servers for f in FAMILIES.values()) == 1
    assert max(f.sizes.max_servers for f in FAMILIES.values()) >= 100
    servers = {cell.num_servers for cells in references.values() for cell in cells}
    assert {1, 2, 3, 4, 5} <= servers and max(servers) >= 100


# Local CPUs ---------------------------------------------------------------------------------


@pytest.mark.parametrize("name", NAMES)
def test_local_fraction_zero_disables_and_positive_enables(name):
    off = FAMILIES[name].with_local_fraction(0.0)
    on = FAMILIES[name].with_local_fraction(0.5)
    for seed in range(3):
        assert not bool((off(torch.Generator().manual_seed(seed)).local_cpu > 0).any())
        cell = on(torch.Generator().manual_seed(seed))
        assert int((cell.local_cpu > 0).sum()) == math.ceil(0.5 * cell.num_users)
        local = cell.local_cpu[cell.local_cpu > 0]
        low, high = (3e8, 3e9) if is_si(cell) else (0.0, 0.3)
        assert bool((local >= low).all() and (local <= high).all())


def test_default_mixes_cells_with_and_without_local_cpus(references):
    fractions = [s["local_fraction"] for cells in references.values() for s in stats_of(cells)]
    assert min(fractions) == 0 and max(fractions) > 0.5
    assert 0.2 < statistics.mean(f > 0 for f in fractions) < 0.8


# Mixture -------------------------------------------------------------------------------------


def test_mixture_groups_are_one_family_and_size_with_about_equal_links():
    mixture = Mixture()
    generator = torch.Generator().manual_seed(2)
    seen = set()
    for _ in range(15):
        name, cells = mixture.group(generator)
        seen.add(name)
        assert 2 <= len(cells) <= 64
        assert len({(c.num_users, c.num_servers) for c in cells}) == 1
        links = sum(c.num_links for c in cells)
        assert links >= 10_000 or len(cells) == 64
        assert links - cells[-1].num_links < 10_000 or len(cells) == 2
    assert len(seen) >= 4


def test_mixture_is_reproducible_and_respects_weights():
    first = Mixture()(torch.Generator().manual_seed(4))
    again = Mixture()(torch.Generator().manual_seed(4))
    assert len(first) == len(again) and all(same(a, b) for a, b in zip(first, again))
    only = Mixture(weights={"overload": 1.0})
    assert {only.group(torch.Generator().manual_seed(s))[0] for s in range(5)} == {"overload"}
    with pytest.raises(ValueError):
        Mixture(weights={"nonsense": 1.0})


# describe() and the radio formulas, checked by hand ------------------------------------------------


def test_describe_two_users_sharing_one_server():
    # SNRs g p_max / sigma2 = 10 and 100 (10 dB, 20 dB); both pick server 0, so each hears the
    # other: INR 100 (20 dB) and 10 (10 dB), median 15 dB > 3 dB: interference-limited.
    cell = Scenario.from_links([1.0, 1.0], [1.0], [0, 1], [0, 0], [1e-8, 1e-7], Params(noise_power=1e-9))
    s = describe(cell)
    assert (s["num_users"], s["num_servers"], s["num_links"], s["link_density"]) == (2, 1, 2, 1.0)
    assert s["snr_db_p50"] == pytest.approx(15.0) and s["inr_db_median"] == pytest.approx(15.0)
    assert s["snr_below_0db_fraction"] == 0 and s["spread_db_max"] == 0
    assert s["regime"] == "interference-limited"


def test_describe_lone_user_is_noise_limited_with_its_spread():
    # One user, SNRs 0.1 (-10 dB) and 100 (20 dB): spread 30 dB, half the links below 0 dB,
    # and nobody else sends, so the interference is 0: noise-limited.
    cell = Scenario.from_links(
        [1.0], [1.0, 1.0], [0, 0], [0, 1], [1e-10, 1e-7], Params(noise_power=1e-9), local_cpu=[0.5]
    )
    s = describe(cell)
    assert s["spread_db_max"] == pytest.approx(30.0) and s["snr_below_0db_fraction"] == 0.5
    assert s["best_snr_db_median"] == pytest.approx(20.0) and s["local_fraction"] == 1.0
    assert s["regime"] == "noise-limited"


def test_radio_formulas_by_hand():
    # Free space: 20 log10(4 pi d f / c); at 1 m and 1 GHz that is 32.44 dB.
    assert float(free_space_loss_db(torch.tensor(1.0), 1.0)) == pytest.approx(
        20 * math.log10(4 * math.pi * 1e9 / 299_792_458.0), abs=0.01
    )
    # UMi breakpoint at 3.5 GHz: 4 x 9 x 0.5 x 3.5e9 / c = 210.1 m.
    assert breakpoint_m(10.0, 3.5) == pytest.approx(210.1, abs=0.1)
    # UMi LOS at d3 = 100 m, 3.5 GHz (below the breakpoint): 32.4 + 21 x 2 + 20 log10(3.5) = 85.28 dB.
    d = torch.tensor([100.0], dtype=torch.float64)
    assert float(los_loss_db(UMI, d, d, 3.5, 10.0)) == pytest.approx(85.28, abs=0.01)
    # UMa NLOS at 1 km, 2 GHz: 13.54 + 39.08 x 3 + 20 log10(2) = 136.80 dB.
    assert float(nlos_loss_db(UMA, torch.tensor([1000.0]), 2.0)) == pytest.approx(136.80, abs=0.01)
    # UMi LOS probability: 1 up to 18 m; at 36 m, 0.5 + e^-1 x 0.5 = 0.684.
    assert los_probability(UMI, torch.tensor([10.0, 36.0])).tolist() == pytest.approx([1.0, 0.6839], abs=1e-4)
    # Thermal noise over 1 MHz with a 0 dB noise figure: -114 dBm = 3.98e-15 W.
    assert thermal_noise_w(1e6, 0.0) == pytest.approx(3.981e-15, rel=1e-3)


def test_a_300_server_cell_is_generated_fast():
    family, generator = FAMILIES["large_sparse"], torch.Generator().manual_seed(0)
    family(generator, num_servers=300, num_users=1500)
    times = []
    for _ in range(3):
        started = time.perf_counter()
        family(generator, num_servers=300, num_users=1500)
        times.append(time.perf_counter() - started)
    assert min(times) < 0.1
