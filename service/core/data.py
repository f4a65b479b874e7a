"""Synthetic scenarios: the paper's distribution across scales, and the same cells in real units.

The paper draws d_i, f_j, h_ij ~ U(0, 1) i.i.d. with b = 1, sigma2 = 1e-9, c = 1, p_max = 1.
:class:`PaperDistribution` draws such cells with M servers in a range and N = ratio * M
users, and can re-express a fraction of them in real units (bits, cycles/s, gains around
1e-10 with a noise that keeps the paper's SNR), which :func:`service.core.problem.normalise`
must map back to the same proportions. Every draw takes an explicit ``torch.Generator``,
so a seed fixes the data.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from service.core.problem import Params, Scenario

# Seed of the held-out set: fixed so every run, checkpoint and benchmark sees the same cells.
HELD_OUT_SEED = 20240917
# Links of the reference cell (N = 30, M = 10) that sizes equal-cost training groups.
REFERENCE_LINKS = 300


def paper_scenario(num_users: int, num_servers: int, generator: torch.Generator, link_density: float = 1.0) -> Scenario:
    """One cell of the paper's distribution; with ``link_density`` < 1 each link exists
    with that probability (every user keeps at least its strongest link)."""
    task = _uniform_positive(num_users, generator)
    cpu = _uniform_positive(num_servers, generator)
    gain = _uniform_positive(num_users * num_servers, generator).reshape(num_users, num_servers)
    if link_density < 1.0:
        keep = torch.rand(num_users, num_servers, generator=generator, dtype=torch.float64) < link_density
        keep |= gain == gain.amax(-1, keepdim=True)
        gain = gain * keep
    return Scenario(task, cpu, gain, Params())


def _uniform_positive(count: int, generator: torch.Generator) -> torch.Tensor:
    """U(0, 1) samples bounded away from 0, since a task size or CPU of exactly 0 is invalid."""
    return torch.rand(count, generator=generator, dtype=torch.float64).clamp(min=1e-6)


def _log_uniform(low: float, high: float, generator: torch.Generator) -> float:
    draw = float(torch.rand((), generator=generator, dtype=torch.float64))
    return math.exp(math.log(low) + draw * (math.log(high) - math.log(low)))


def to_real_units(scenario: Scenario, generator: torch.Generator) -> Scenario:
    """The same cell in real units, with the same optimal proportions.

    Task sizes become 1e4..1e7 bits, bandwidth 1e5..2e7 Hz, 10..1000 cycles per bit,
    p_max 0.05..2 W and gains around 1e-12..1e-8. CPU is scaled by c·b and the noise by
    p_max·(gain unit), the two ratios that keep the computing/transmission balance and
    every SINR of the normalised cell (SPEC section 1, "Scale").
    """
    bits = _log_uniform(1e4, 1e7, generator)
    bandwidth = _log_uniform(1e5, 2e7, generator)
    cycles = _log_uniform(10.0, 1000.0, generator)
    p_max = _log_uniform(0.05, 2.0, generator)
    gain_unit = _log_uniform(1e-12, 1e-8, generator)
    noise = scenario.params.noise_power * gain_unit * p_max / scenario.params.p_max
    params = Params(bandwidth=bandwidth, noise_power=noise, cycles_per_bit=cycles, p_max=p_max)
    cpu_unit = cycles * bandwidth / (scenario.params.cycles_per_bit * scenario.params.bandwidth)
    return Scenario(scenario.task_size * bits, scenario.cpu * cpu_unit, scenario.gain * gain_unit, params)


@dataclass(frozen=True)
class PaperDistribution:
    """A sampler of training batches: each call draws one group of cells of one size.

    M is uniform in [min_servers, max_servers], N = round(ratio * M) with the ratio uniform
    in [min_ratio, max_ratio]. One size per group keeps padding (wasted compute) at zero; the
    sizes still mix across groups. A group holds ``group_size`` cells, or with ``equal_links``
    as many as cost about the same as ``group_size`` reference cells. A
    ``real_units_fraction`` of cells is re-expressed in real units and a ``sparse_fraction``
    drops links at random, so normalisation and absent links are both exercised in training.
    """

    min_servers: int = 2
    max_servers: int = 35
    min_ratio: float = 2.0
    max_ratio: float = 4.0
    group_size: int = 32
    real_units_fraction: float = 0.1
    sparse_fraction: float = 0.1
    sparse_density: float = 0.5
    equal_links: bool = False

    def __post_init__(self) -> None:
        if not 1 <= self.min_servers <= self.max_servers:
            raise ValueError("need 1 <= min_servers <= max_servers")
        if not 0 < self.min_ratio <= self.max_ratio:
            raise ValueError("need 0 < min_ratio <= max_ratio")

    def size(self, generator: torch.Generator) -> tuple[int, int]:
        servers = int(torch.randint(self.min_servers, self.max_servers + 1, (), generator=generator))
        ratio = self.min_ratio + float(torch.rand((), generator=generator)) * (self.max_ratio - self.min_ratio)
        return max(1, round(ratio * servers)), servers

    def __call__(self, generator: torch.Generator) -> list[Scenario]:
        users, servers = self.size(generator)
        return [self.scenario(users, servers, generator) for _ in range(self.group_count(users, servers))]

    def group_count(self, users: int, servers: int) -> int:
        """Cells in a group of this size: ``group_size``, or with ``equal_links`` as many as
        hold ``group_size`` reference cells' worth of links, so every step costs the same."""
        if not self.equal_links:
            return self.group_size
        count = round(self.group_size * REFERENCE_LINKS / (users * servers))
        return max(2, min(4 * self.group_size, count))

    def scenario(self, users: int, servers: int, generator: torch.Generator) -> Scenario:
        sparse = float(torch.rand((), generator=generator)) < self.sparse_fraction
        cell = paper_scenario(users, servers, generator, self.sparse_density if sparse else 1.0)
        if float(torch.rand((), generator=generator)) < self.real_units_fraction:
            cell = to_real_units(cell, generator)
        return cell


def held_out_set(
    count: int = 64, seed: int = HELD_OUT_SEED, distribution: PaperDistribution = PaperDistribution()
) -> list[Scenario]:
    """A fixed validation set: ``count`` cells, each of its own size, from ``distribution``."""
    generator = torch.Generator().manual_seed(seed)
    cells = []
    for _ in range(count):
        users, servers = distribution.size(generator)
        cells.append(distribution.scenario(users, servers, generator))
    return cells


def paper_instances(num_users: int, num_servers: int, count: int, seed: int) -> list[Scenario]:
    """``count`` fresh paper-distribution cells of one size (the benchmark's instances)."""
    generator = torch.Generator().manual_seed(seed)
    return [paper_scenario(num_users, num_servers, generator) for _ in range(count)]
