import math
import random

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from service.core.problem.feasibility import (
    allocation_from_choice,
    fallback_choice,
    feasibility_violations,
    make_feasible,
)
from service.core.problem.objective import user_delays
from service.core.problem.types import Allocation, Batch, Params, Scenario, collate
from service.core.problem.units import TINY, NumericalRangeError, _times, denormalise, normalise
from tests.service.core.problem.cells import log_uniform, random_batch, random_scenario

from .test_feasibility import garbage

PROPERTY = settings(max_examples=40, deadline=None)
CANONICAL_FIELDS = (
    "task_size",
    "cpu",
    "local_cpu",
    "gain",
    "link_user",
    "link_server",
    "bandwidth",
    "noise_power",
    "cycles_per_bit",
    "p_max",
    "link_offsets",
)


def test_canonical_units_by_hand():
    # d = [1, 3]: mean 2, task_unit 4 -> [0.25, 0.75]. c b = 100 * 1e6 = 1e8: cpu 2e9 -> 20,
    # local 1e8 -> 1. Gains g p_max / sigma2 = 1e-10 * 0.5 / 1e-13 = 500 and 2e-12 * 0.5 / 1e-13 = 10.
    params = Params(bandwidth=1e6, noise_power=1e-13, cycles_per_bit=100.0, p_max=0.5)
    cell = Scenario.from_links([1.0, 3.0], [2e9], [0, 1], [0, 0], [1e-10, 2e-12], params, local_cpu=[1e8, 0.0])
    canonical, scale = normalise(cell.as_batch())
    assert canonical.task_size.tolist() == [0.25, 0.75]
    assert canonical.cpu.tolist() == pytest.approx([20.0], rel=1e-15)
    assert canonical.local_cpu.tolist() == pytest.approx([1.0, 0.0], rel=1e-15)
    assert canonical.gain.tolist() == pytest.approx([500.0, 10.0], rel=1e-15)
    for name in ("bandwidth", "noise_power", "cycles_per_bit", "p_max"):
        assert getattr(canonical, name).tolist() == [1.0]
    # delay_unit = task_unit / b = 4e-6.
    assert scale.task_unit.tolist() == [4.0]
    assert scale.delay_unit.tolist() == pytest.approx([4e-6], rel=1e-15)
    # Canonical power 0.5 -> 0.25 W; canonical cpu 10 -> 1e9 cycles/s.
    back = denormalise(
        Allocation(
            torch.tensor([1.0, 1.0]), torch.tensor([0.5, 1.0]), torch.tensor([10.0, 10.0]), torch.tensor([0.0, 0.0])
        ),
        scale,
    )
    assert back.power.tolist() == [0.25, 0.5]
    assert back.cpu_share.tolist() == pytest.approx([1e9, 1e9], rel=1e-15)


def real_units(cell: Scenario, rng: random.Random) -> tuple[Scenario, float]:
    """The same cell in SI-like units: bits, cycles/s, tiny gains (returns it and the task factor)."""
    bits, gain_factor = log_uniform(rng, 1e3, 1e7), log_uniform(rng, 1e-14, 1e-8)
    bandwidth, cycles, p_max = log_uniform(rng, 1e5, 1e7), log_uniform(rng, 10.0, 1e3), log_uniform(rng, 0.01, 1.0)
    p = cell.params
    params = Params(
        bandwidth=p.bandwidth * bandwidth,
        noise_power=p.noise_power * gain_factor,
        cycles_per_bit=p.cycles_per_bit * cycles,
        p_max=p.p_max * p_max,
    )
    cycle_rate = cycles * bandwidth
    real = Scenario(
        cell.task_size * bits,
        cell.cpu * cycle_rate,
        cell.link_user,
        cell.link_server,
        cell.gain * gain_factor / p_max,
        cell.local_cpu * cycle_rate,
        params,
    )
    return real, bits


@PROPERTY
@given(seed=st.integers(0, 2**31))
def test_real_units_give_the_same_canonical_cell(seed):
    rng = random.Random(seed)
    cell = random_scenario(rng, rng.randint(1, 5), rng.randint(1, 3), 0.6, 0.5)
    real, _ = real_units(cell, rng)
    canonical, _ = normalise(cell.as_batch())
    canonical_real, _ = normalise(real.as_batch())
    for name in CANONICAL_FIELDS:
        assert getattr(canonical_real, name).tolist() == pytest.approx(getattr(canonical, name).tolist(), rel=1e-12), (
            name
        )


@PROPERTY
@given(seed=st.integers(0, 2**31), factor=st.floats(-100, 100))
def test_scaling_per_spec_leaves_canonical_cells_unchanged(seed, factor):
    cell = random_scenario(random.Random(seed), 4, 3, 0.7, 0.5)
    a = 10.0**factor
    p = cell.params
    cases = {
        # Every d by a: every delay by a, proportions unchanged.
        "tasks": Scenario(cell.task_size * a, cell.cpu, cell.link_user, cell.link_server, cell.gain, cell.local_cpu, p),
        # f and f_loc by a scale computing by 1/a; with c by a as well, nothing changes.
        "cpus": Scenario(
            cell.task_size,
            cell.cpu * a,
            cell.link_user,
            cell.link_server,
            cell.gain,
            cell.local_cpu * a,
            Params(p.bandwidth, p.noise_power, p.cycles_per_bit * a, p.p_max),
        ),
        # h and sigma2 together: the SINR is unchanged.
        "channel": Scenario(
            cell.task_size,
            cell.cpu,
            cell.link_user,
            cell.link_server,
            cell.gain * a,
            cell.local_cpu,
            Params(p.bandwidth, p.noise_power * a, p.cycles_per_bit, p.p_max),
        ),
        # p_max by a with h by 1/a: the same full-power SNRs.
        "power": Scenario(
            cell.task_size,
            cell.cpu,
            cell.link_user,
            cell.link_server,
            cell.gain / a,
            cell.local_cpu,
            Params(p.bandwidth, p.noise_power, p.cycles_per_bit, p.p_max * a),
        ),
    }
    reference, _ = normalise(cell.as_batch())
    for case, scaled in cases.items():
        canonical, _ = normalise(scaled.as_batch())
        for name in CANONICAL_FIELDS:
            assert getattr(canonical, name).tolist() == pytest.approx(getattr(reference, name).tolist(), rel=1e-13), (
                case,
                name,
            )


@PROPERTY
@given(seed=st.integers(0, 2**31), scenarios=st.integers(1, 3))
def test_the_canonical_objective_is_the_true_one_in_delay_units(seed, scenarios):
    rng = random.Random(seed)
    cells = [
        real_units(random_scenario(rng, rng.randint(1, 4), rng.randint(1, 3), 0.6, 0.5), rng)[0]
        for _ in range(scenarios)
    ]
    batch = collate(cells)
    canonical, scale = normalise(batch)
    # No extreme outputs here: 1e300 next to 1 leaves a 1e-300 power, and times a 1e-14 gain
    # that is subnormal in watts, so the true-unit objective could not be evaluated precisely.
    allocation = make_feasible(
        canonical,
        *(
            garbage(rng, size, extreme=False)
            for size in (canonical.num_links, canonical.num_users, canonical.num_links, canonical.num_links)
        ),
    )
    true = denormalise(allocation, scale)
    for b, cell in enumerate(cells):
        assert feasibility_violations(cell, true.scenario(batch, b)) == []
    # Same proportions; powers times p_max; delays times task_unit / b.
    assert true.offload.tolist() == allocation.offload.tolist()
    expected = scale.true_delay(user_delays(canonical, allocation).mean())
    assert user_delays(batch, true).mean().tolist() == pytest.approx(expected.tolist(), rel=1e-10)


def test_denormalise_restores_dropped_links_as_zero():
    # Link e1 has SNR 1e-320 / 1 (subnormal): dropped. u1 keeps e2.
    cell = Scenario.from_links(
        [1.0, 1.0], [1.0, 1.0], [0, 1, 1], [0, 0, 1], [1.0, 1e-320, 2.0], Params(noise_power=1.0)
    )
    canonical, scale = normalise(cell.as_batch())
    assert canonical.link_user.tolist() == [0, 1] and canonical.link_server.tolist() == [0, 1]
    assert scale.link_index.tolist() == [0, 2]
    allocation = allocation_from_choice(canonical, torch.tensor([0, 1]))
    back = denormalise(allocation, scale)
    assert back.offload.tolist() == [1.0, 0.0, 1.0] and back.power.tolist() == [1.0, 0.0, 1.0]
    assert feasibility_violations(cell, back) == []


def test_denormalise_refuses_a_power_that_underflows():
    cell = Scenario.from_links([1.0], [1.0], [0], [0], [1.0], Params(noise_power=1e-290, p_max=1e-300))
    canonical, scale = normalise(cell.as_batch())
    tiny = Allocation(torch.ones(1), torch.tensor([1e-30]), canonical.cpu.clone(), torch.zeros(1))
    with pytest.raises(NumericalRangeError) as error:
        denormalise(tiny, scale)
    assert (error.value.entity, error.value.index, error.value.quantity) == ("link", 0, "power")


def cell(task, cpu, gain, local=None, **params) -> Scenario:
    """A dense cell with paper defaults except ``params``."""
    return Scenario.from_dense(task, cpu, gain, Params(**params), local_cpu=local)


PAPER = dict(task=[0.3, 0.8, 0.5], cpu=[0.6, 0.9], gain=[[0.4, 0.7], [0.9, 0.2], [0.5, 0.6]])
ONE_LINK = dict(cpu=[1.0], gain=[[1.0], [1.0]])

EXTREMES = {
    # name: (cell or list of cells, None if it normalises, else (entity, index, quantity, scenario))
    "paper draw": (cell(**PAPER), None),
    "tasks of 1e308 (their sum overflows)": (cell([1e308, 1.5e308, 1e308], PAPER["cpu"], PAPER["gain"]), None),
    "subnormal tasks, all equal": (cell([5e-324, 5e-324], **ONE_LINK), None),
    "tasks 1e-300 and 1e-310 (a subnormal)": (cell([1e-300, 1e-310], **ONE_LINK), None),
    "tasks 1e308 and 1e-300": (cell([1e308, 1e-300], **ONE_LINK), ("user", 1, "task_size", 0)),
    "tasks 1e308 and 1e-5 (subnormal ratio)": (cell([1e308, 1e-5], **ONE_LINK), ("user", 1, "task_size", 0)),
    "gain and noise 1e308": (cell([1.0], [1.0], [[1e308]], noise_power=1e308), None),
    "subnormal gain over noise 1e-300": (cell([1.0], [1.0], [[1e-310]], noise_power=1e-300), None),
    "p_max 1e-300": (cell([1.0], [1.0], [[1.0]], noise_power=1e-290, p_max=1e-300), None),
    "p_max 5e-324": (cell([1.0], [1.0], [[1.0]], p_max=5e-324), ("params", None, "p_max", 0)),
    "noise 5e-324": (cell([1.0], [1.0], [[1e-320]], noise_power=5e-324), ("params", None, "noise_power", 0)),
    "bandwidth 1e-310": (cell([1.0], [1.0], [[1.0]], bandwidth=1e-310), ("params", None, "bandwidth", 0)),
    "cycles per bit 1e-320": (
        cell([1.0], [1.0], [[1.0]], cycles_per_bit=1e-320),
        ("params", None, "cycles_per_bit", 0),
    ),
    "bandwidth 1e-300 (cpu 1e300 canonical)": (cell([1.0], [1.0], [[1.0]], bandwidth=1e-300), None),
    "bandwidth 1e300, c 1e-300": (cell([1.0], [1.0], [[1.0]], bandwidth=1e300, cycles_per_bit=1e-300), None),
    "c 1e300 with cpu 1e300": (cell([1.0], [1e300], [[1.0]], cycles_per_bit=1e300), None),
    "cpu 1e308 over b 1e-10": (cell([1.0], [1e308], [[1.0]], bandwidth=1e-10), ("server", 0, "cpu", 0)),
    "subnormal cpu": (cell([1.0, 1.0], [1.0, 5e-324], [[1.0, 1.0], [1.0, 0.0]]), ("server", 1, "cpu", 0)),
    "cpu 1e-305: computing delay over 1e300": (cell([1.0], [1e-305], [[1.0]], noise_power=1.0), ("user", 0, "cpu", 0)),
    "cpu 1e308": (cell([1.0], [1e308], [[1.0]]), None),
    "gain 1e308 over noise 1e-9": (cell([1.0], [1.0], [[1e308]]), ("link", 0, "gain", 0)),
    "two SNRs of 1e308 on one server": (
        cell([1.0, 1.0], [1.0], [[1e308], [1e308]], noise_power=1.0),
        ("server", 0, "gain", 0),
    ),
    "gain 5e-324: the link underflows": (
        cell([1.0, 1.0], [1.0, 1.0], [[1.0, 0.0], [0.0, 5e-324]]),
        ("user", 1, "gain", 0),
    ),
    "gain 5e-324 with a local CPU": (cell([1.0, 1.0], [1.0, 1.0], [[1.0, 0.0], [0.0, 5e-324]], [0.0, 0.5]), None),
    "noise 1e308: SNR 1e-308 is subnormal": (cell([1.0], [1.0], [[1.0]], noise_power=1e308), ("user", 0, "gain", 0)),
    "SNR 1e-300: delay 3.5e299": (cell([1.0], [1.0], [[1e-300]], noise_power=1.0), None),
    "SNR 1e-301: delay 3.5e300": (cell([1.0], [1.0], [[1e-301]], noise_power=1.0), ("user", 0, "gain", 0)),
    "SNRs 1e-100 and 1e100": (cell([1.0, 2.0], [1.0, 1.0], [[1e-100, 0.0], [0.0, 1e100]], noise_power=1.0), None),
    "local-only user": (cell([1.0, 1.0], [1.0], [[1.0], [0.0]], [0.0, 1e-5]), None),
    "local-only user with a subnormal CPU": (
        cell([1.0, 1.0], [1.0], [[1.0], [0.0]], [0.0, 5e-324]),
        ("user", 1, "local_cpu", 0),
    ),
    "local CPU 1e308 over b 1e-10": (
        cell([1.0], [1.0], [[1.0]], [1e308], bandwidth=1e-10),
        ("user", 0, "local_cpu", 0),
    ),
    "drowned by a 1e200 SNR": (
        Scenario.from_links([0.5, 0.5], [1.0], [0, 1], [0, 0], [1e200, 1e-110], Params(noise_power=1.0)),
        ("user", 1, "gain", 0),
    ),
    "drowned but a quiet server": (
        Scenario.from_links(
            [0.5, 0.5], [1.0, 1.0], [0, 1, 1], [0, 0, 1], [1e200, 1e-110, 1e-200], Params(noise_power=1.0)
        ),
        None,
    ),
    "infinite task": (
        Scenario.from_links([1.0, math.inf], [1.0], [0, 1], [0, 0], [1.0, 1.0]),
        ("user", 1, "task_size", 0),
    ),
    "second scenario hopeless": ([cell(**PAPER), cell([1e308, 1e-300], **ONE_LINK)], ("user", 1, "task_size", 1)),
    "extremes next to the paper draw": (
        [cell(**PAPER), cell([1e308, 1.5e308], [1e-200, 1e300], [[1e-100, 1e100], [1e50, 0.0]], noise_power=1.0)],
        None,
    ),
}


def assert_canonical_is_sound(batch: Batch, canonical: Batch) -> None:
    for name in ("task_size", "cpu", "gain"):
        values = getattr(canonical, name)
        assert bool((torch.isfinite(values) & (values >= TINY)).all()), name
    local = canonical.local_cpu
    assert bool(((local == 0) | (torch.isfinite(local) & (local >= TINY))).all())
    for name in ("bandwidth", "noise_power", "cycles_per_bit", "p_max"):
        assert getattr(canonical, name).tolist() == [1.0] * batch.num_scenarios
    # Each user's best option (local, else its strongest safe link) at full power is finite,
    # and so is the repair of garbage.
    best = allocation_from_choice(canonical, fallback_choice(canonical))
    assert bool(torch.isfinite(user_delays(canonical, best).per_user).all())
    rng = random.Random(0)
    repaired = make_feasible(
        canonical,
        garbage(rng, canonical.num_links),
        garbage(rng, canonical.num_users),
        garbage(rng, canonical.num_links),
    )
    for b in range(canonical.num_scenarios):
        assert feasibility_violations(canonical.scenario(b), repaired.scenario(canonical, b)) == []


@pytest.mark.parametrize("name", list(EXTREMES))
def test_normalise_across_the_float64_range(name):
    cells, expected = EXTREMES[name]
    batch = collate(cells if isinstance(cells, list) else [cells])
    if expected is None:
        canonical, _ = normalise(batch)
        assert_canonical_is_sound(batch, canonical)
        return
    with pytest.raises(NumericalRangeError) as error:
        normalise(batch)
    found = error.value
    assert (found.entity, found.index, found.quantity, found.scenario) == expected, found.message


def test_error_messages_name_the_cell_part():
    with pytest.raises(NumericalRangeError, match=r"^user 1 of scenario 0: task_size 1e-300 is too small"):
        normalise(cell([1e308, 1e-300], **ONE_LINK).as_batch())
    assert issubclass(NumericalRangeError, ValueError)


@PROPERTY
@given(seed=st.integers(0, 2**31), scenarios=st.integers(1, 3))
def test_random_cells_normalise_without_dropping_anything(seed, scenarios):
    batch = random_batch(seed, scenarios)
    canonical, scale = normalise(batch)
    assert scale.link_index.tolist() == list(range(batch.num_links))
    assert canonical.local_cpu.gt(0).tolist() == batch.has_local.tolist()
    # The canonical task sizes average 1/2 in every scenario.
    mean = torch.zeros(batch.num_scenarios, dtype=torch.float64).index_add_(0, batch.user_scenario, canonical.task_size)
    counts = (batch.user_offsets[1:] - batch.user_offsets[:-1]).to(torch.float64)
    assert (mean / counts).tolist() == pytest.approx([0.5] * batch.num_scenarios, rel=1e-14)


@pytest.mark.parametrize(
    "value, factors, divisors, expected",
    [
        (1e308, [1e308], [1e308], 1e308),  # the direct product overflows
        (1e-300, [1e-300], [1e-300], 1e-300),  # the direct product underflows
        (3.0, [2.0**1023], [2.0**1023], 3.0),
        (5e-324, [2.0**1000], [], 2.0**-74),  # a subnormal times a huge power of two
        (1e308, [10.0], [], math.inf),  # beyond float64: inf, as exact arithmetic would round
        (1e-308, [1e-20], [], 0.0),
    ],
)
def test_products_are_formed_from_mantissas_and_exponents(value, factors, divisors, expected):
    as_tensor = lambda x: torch.tensor([x], dtype=torch.float64)  # noqa: E731
    result = _times(as_tensor(value), [as_tensor(f) for f in factors], [as_tensor(d) for d in divisors])
    assert float(result[0]) == pytest.approx(expected, rel=1e-15)


def test_delay_units_beyond_float64_still_convert_small_delays():
    # Tasks of 1e308: task_unit = 2 x 1.1667e308 exceeds float64, yet 1e-10 canonical
    # seconds are 2.33e298 true seconds (b = 1).
    _, scale = normalise(cell([1e308, 1.5e308, 1e308], PAPER["cpu"], PAPER["gain"]).as_batch())
    assert scale.task_unit.tolist() == [math.inf]
    expected = 2e-10 * (1e308 / 3 + 1.5e308 / 3 + 1e308 / 3)
    assert scale.true_delay(torch.tensor([1e-10], dtype=torch.float64)).tolist() == pytest.approx([expected], rel=1e-14)


def assert_same_normalisation(batch: Batch) -> None:
    from service.core.problem.units import _fast_normalise, _robust_normalise

    batch = batch.to(torch.float64)
    fast = _fast_normalise(batch)
    assert fast is not None
    robust = _robust_normalise(batch)
    for name in CANONICAL_FIELDS:
        assert torch.equal(getattr(fast[0], name), getattr(robust[0], name)), name
    for name in ("task_peak", "task_mean_ratio", "link_index", "link_scenario", "link_offsets"):
        assert torch.equal(getattr(fast[1], name), getattr(robust[1], name)), name
    assert fast[1].num_links == robust[1].num_links


@PROPERTY
@given(seed=st.integers(0, 2**31), scenarios=st.integers(1, 3))
def test_the_fast_path_normalises_exactly_as_the_robust_path(seed, scenarios):
    assert_same_normalisation(random_batch(seed, scenarios))


@pytest.mark.parametrize("scale", [1e-40, 1.0, 1e40])
def test_the_fast_path_holds_across_its_range_and_leaves_the_rest_to_the_robust_path(scale):
    from service.core.problem.units import _fast_normalise

    real = Params(bandwidth=1e7, noise_power=1e-13 * scale, cycles_per_bit=500.0, p_max=0.2)
    inside = Scenario.from_dense([1e6, 3e6], [2e10, 4e9], [[1e-11 * scale, 3e-13 * scale]] * 2, real)
    assert_same_normalisation(inside.as_batch())
    # An SNR of 1e80 is outside the fast range: the robust path (which still accepts it) decides.
    loud = Scenario.from_dense([1.0, 2.0], [1.0], [[1e71], [1.0]], Params())
    assert _fast_normalise(loud.as_batch().to(torch.float64)) is None
    assert normalise(loud.as_batch())[1].num_links == 2


def test_a_range_error_pickles_with_every_field():
    import pickle

    error = NumericalRangeError("link", 3, "gain", "link 3 of scenario 1: too loud", scenario=1)
    copy = pickle.loads(pickle.dumps(error))
    assert (copy.entity, copy.index, copy.quantity, copy.message, copy.scenario) == (
        "link",
        3,
        "gain",
        error.message,
        1,
    )
