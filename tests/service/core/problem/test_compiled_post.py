"""The compiled post-processing steps against the tensor functions they stand in for, bit for
bit, on random cells of every family, batched, with users without links or local CPUs."""

import pytest
import torch

from service.core.data import FAMILIES
from service.core.model import LinkOutputs
from service.core.postprocess import link_power, network_choice, one_hot_allocation, tensor_one_hot_allocation
from service.core.problem import LOCAL, Batch, best_snr_choice, collate, fill_server_power, grouped_power, normalise
from service.core.problem.compiled_post import (
    compiled_best_snr_choice,
    compiled_fill_server_power,
    compiled_grouped_power,
    compiled_one_hot_allocation,
    network_association_start,
)
from tests.service.core.problem.cells import random_batch


def family_batch(seed: int, local_fraction: float | None) -> Batch:
    """One canonical batch of a cell of every family (small sizes), so scenarios of every kind share it."""
    generator = torch.Generator().manual_seed(seed)
    cells = []
    for family in FAMILIES.values():
        servers = min(max(family.sizes.min_servers, 5), family.sizes.max_servers)
        cells.append(family.with_local_fraction(local_fraction)(generator, num_servers=servers))
    return normalise(collate(cells))[0]


def batches() -> list[tuple[str, Batch]]:
    found = [
        (f"families-{seed}-{fraction}", family_batch(seed, fraction)) for seed in (0, 1) for fraction in (0.0, 0.5)
    ]
    # density 0.4: users without links (local only); local_share 0.5: devices without a CPU.
    found += [(f"random-{seed}", random_batch(seed, 10, 6, 4, density=0.4, local_share=0.5)) for seed in range(3)]
    found += [(f"single-{seed}", normalise(random_batch(seed, 1, 8, 3))[0]) for seed in range(2)]
    return found


BATCHES = batches()


def random_scores(batch: Batch, seed: int) -> LinkOutputs:
    generator = torch.Generator().manual_seed(seed)

    def draw(size: int) -> torch.Tensor:
        # float32 outputs, as the network's, read as float64; a few exact ties.
        values = (3 * torch.randn(size, generator=generator)).to(torch.float64)
        if size > 2:
            values[1] = values[0]
        return values

    return LinkOutputs(draw(batch.num_links), draw(batch.num_links), draw(batch.num_links), draw(batch.num_users))


def random_choice(batch: Batch, seed: int) -> torch.Tensor:
    """Each user on a random one of its links, or LOCAL (always where it has no link)."""
    generator = torch.Generator().manual_seed(seed)
    choice = torch.full((batch.num_users,), LOCAL, dtype=torch.int64)
    pick = torch.rand(batch.num_links, generator=generator)
    order = torch.argsort(pick)
    choice[batch.link_user[order]] = order  # the last write per user wins: a random link
    local = (torch.rand(batch.num_users, generator=generator) < 0.3) & batch.has_local
    return torch.where(local, LOCAL, choice)


def random_power(batch: Batch, seed: int) -> torch.Tensor:
    generator = torch.Generator().manual_seed(seed)
    power = torch.rand(batch.num_links, generator=generator, dtype=torch.float64) * batch.per_link(batch.p_max)
    power[::7] = 0.0
    return power


def same(first: torch.Tensor, second: torch.Tensor) -> bool:
    return first.dtype == second.dtype and torch.equal(first, second)


@pytest.mark.parametrize("name, batch", BATCHES, ids=[name for name, _ in BATCHES])
def test_the_network_association_matches_network_choice_and_link_power(name, batch):
    for seed in range(3):
        scores = random_scores(batch, seed)
        choice, power = network_association_start(batch, scores.offload, scores.local, scores.power)
        assert same(choice, network_choice(batch, scores))
        assert same(power, link_power(batch, scores))


@pytest.mark.parametrize("name, batch", BATCHES, ids=[name for name, _ in BATCHES])
def test_the_power_fill_and_control_match_the_tensor_versions(name, batch):
    for seed in range(3):
        choice, power = random_choice(batch, seed), random_power(batch, seed)
        filled = fill_server_power(batch, choice, power)
        assert same(compiled_fill_server_power(batch, choice, power), filled)
        for initial in (filled, power):
            assert same(compiled_grouped_power(batch, choice, initial, 10), grouped_power(batch, choice, initial, 10))


@pytest.mark.parametrize("name, batch", BATCHES, ids=[name for name, _ in BATCHES])
def test_the_floor_choice_and_the_one_hot_allocation_match(name, batch):
    assert same(compiled_best_snr_choice(batch), best_snr_choice(batch))
    for seed in range(3):
        choice, power = random_choice(batch, seed), random_power(batch, seed)
        compiled = compiled_one_hot_allocation(batch, choice, power)
        reference = tensor_one_hot_allocation(batch, choice, power)
        for field in ("offload", "power", "cpu_share", "local_offload"):
            assert same(getattr(compiled, field), getattr(reference, field)), field
        assert same(one_hot_allocation(batch, choice, power).cpu_share, reference.cpu_share)


def test_every_user_local_leaves_no_member_to_control():
    batch = random_batch(3, 4, 5, 3, density=0.4, local_share=1.0)
    choice = torch.full((batch.num_users,), LOCAL, dtype=torch.int64)
    power = random_power(batch, 0)
    assert same(compiled_grouped_power(batch, choice, power, 10), grouped_power(batch, choice, power, 10))
    assert same(compiled_fill_server_power(batch, choice, power), fill_server_power(batch, choice, power))


def test_nan_scores_choose_as_the_tensor_version_does():
    _, batch = BATCHES[0]
    scores = random_scores(batch, 5)
    for field in ("offload", "local"):
        getattr(scores, field)[::5] = float("nan")
    choice, power = network_association_start(batch, scores.offload, scores.local, scores.power)
    assert same(choice, network_choice(batch, scores))
    assert same(power, link_power(batch, scores))
