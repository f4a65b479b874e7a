"""The compiled normalisation fast path and raw-unit scaling against their tensor versions, bit for bit."""

import dataclasses
import random

import pytest
import torch

from service.core.data import FAMILIES, to_real_units
from service.core.problem import Allocation, Batch, NumericalRangeError, collate, denormalise, normalise
from service.core.problem.units import _fast_normalise, _tensor_fast_normalise, _tensor_raw_units
from tests.service.core.problem.cells import random_batch, random_shares


def family_batches(seed: int) -> list[Batch]:
    generator = torch.Generator().manual_seed(seed)
    cells = []
    for family in FAMILIES.values():
        servers = min(max(family.sizes.min_servers, 5), family.sizes.max_servers)
        cells.append(family.with_local_fraction(0.5)(generator, num_servers=servers))
    real = [to_real_units(cell, generator) for cell in cells]
    return [collate(cells), collate(real), *(cell.as_batch() for cell in real[:3])]


BATCHES = [*family_batches(0), *family_batches(1), *(random_batch(seed, 8, 6, 4, 0.4, 0.5) for seed in range(3))]


def assert_same_tensors(first, second) -> None:
    for name in first.__dataclass_fields__:
        a, b = getattr(first, name), getattr(second, name)
        if isinstance(a, torch.Tensor):
            assert a.dtype == b.dtype and torch.equal(a, b), name
        else:
            assert a == b, name


@pytest.mark.parametrize("index", range(len(BATCHES)))
def test_the_compiled_fast_path_gives_the_tensor_fast_paths_bits(index):
    batch = BATCHES[index].to(torch.float64)
    compiled, reference = _fast_normalise(batch), _tensor_fast_normalise(batch)
    assert compiled is not None and reference is not None
    for first, second in zip(compiled, reference):
        assert_same_tensors(first, second)


@pytest.mark.parametrize(
    "change",
    [
        {"gain": 1e-70},  # a canonical gain below SAFE_LOW
        {"cpu": 1e70},  # a canonical CPU above SAFE_HIGH
        {"task_size": 0.0},  # a task that is not positive
        {"local_cpu": 1e-80},  # a local CPU below the safe range
        {"p_max": 5e-324},  # a subnormal parameter
    ],
)
def test_both_fast_paths_decline_the_same_cells(change):
    batch = BATCHES[0].to(torch.float64)
    ((name, value),) = change.items()
    tensor = getattr(batch, name).clone()
    tensor[0] = value
    changed = dataclasses.replace(batch, **{name: tensor})
    assert _fast_normalise(changed) is None and _tensor_fast_normalise(changed) is None


@pytest.mark.parametrize("index", range(len(BATCHES)))
def test_the_compiled_raw_units_give_the_tensor_scalings_bits(index):
    canonical, scale = normalise(BATCHES[index])
    rng = random.Random(index)
    power = random_shares(rng, canonical.num_links)
    cpu = random_shares(rng, canonical.num_links) * canonical.per_link(torch.ones(canonical.num_scenarios))
    allocation = Allocation(
        random_shares(rng, canonical.num_links), power, cpu, random_shares(rng, canonical.num_users)
    )
    raw = denormalise(allocation, scale)
    expected_power, expected_cpu = _tensor_raw_units(power, cpu, scale)
    assert torch.equal(raw.power, expected_power) and torch.equal(raw.cpu_share, expected_cpu)
    assert torch.equal(raw.offload, allocation.offload) and torch.equal(raw.local_offload, allocation.local_offload)


def test_a_power_lost_in_raw_units_is_still_named():
    batch = BATCHES[0].to(torch.float64)
    canonical, scale = normalise(batch)
    tiny = dataclasses.replace(scale, p_max=torch.full_like(scale.p_max, 1e-300))
    power = torch.zeros(canonical.num_links, dtype=torch.float64)
    power[3] = 1e-30  # x 1e-300 underflows to 0
    allocation = Allocation(power.clone(), power, torch.zeros_like(power), torch.zeros(canonical.num_users))
    with pytest.raises(NumericalRangeError) as raised:
        denormalise(allocation, tiny)
    assert raised.value.quantity == "power" and raised.value.entity == "link"
    assert raised.value.index == 3 - int(scale.link_offsets[int(scale.link_scenario[3])])
