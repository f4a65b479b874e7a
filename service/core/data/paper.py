"""The paper's draw at a fixed size, and the same cells re-expressed in real units.

:func:`paper_scenario` is the paper's U(0, 1) cell (no local CPUs) that the paper's tables,
the paper benchmark and the warm-up use; :func:`to_real_units` re-expresses a cell in bits,
cycles/s and watts with the same optimal proportions, which normalisation must undo.
"""

from __future__ import annotations

import math

import torch

from service.core.problem import Params, Scenario

from .families import PaperCell

_PAPER = PaperCell()


def paper_scenario(num_users: int, num_servers: int, generator: torch.Generator) -> Scenario:
    """One cell of the paper's distribution: d, f, h ~ U(0, 1), every pair linked."""
    return _PAPER(num_users, num_servers, generator)


def paper_instances(num_users: int, num_servers: int, count: int, seed: int) -> list[Scenario]:
    """``count`` fresh paper-distribution cells of one size, from their own seed."""
    generator = torch.Generator().manual_seed(seed)
    return [paper_scenario(num_users, num_servers, generator) for _ in range(count)]


def _log_uniform(low: float, high: float, generator: torch.Generator) -> float:
    draw = float(torch.rand((), generator=generator, dtype=torch.float64))
    return math.exp(math.log(low) + draw * (math.log(high) - math.log(low)))


def to_real_units(scenario: Scenario, generator: torch.Generator) -> Scenario:
    """The same cell in real units, with the same optimal proportions.

    Task sizes become 1e4..1e7 bits, bandwidth 1e5..2e7 Hz, 10..1000 cycles per bit, p_max
    0.05..2 W and gains around 1e-12..1e-8. CPU (servers' and devices') is scaled by c·b and
    the noise by p_max·(gain unit), the two ratios that keep the computing/transmission
    balance and every SINR of the cell (docs/MODEL.md, "Scale").
    """
    bits = _log_uniform(1e4, 1e7, generator)
    bandwidth = _log_uniform(1e5, 2e7, generator)
    cycles = _log_uniform(10.0, 1000.0, generator)
    p_max = _log_uniform(0.05, 2.0, generator)
    gain_unit = _log_uniform(1e-12, 1e-8, generator)
    old = scenario.params
    noise = old.noise_power * gain_unit * p_max / old.p_max
    params = Params(bandwidth=bandwidth, noise_power=noise, cycles_per_bit=cycles, p_max=p_max)
    cpu_unit = cycles * bandwidth / (old.cycles_per_bit * old.bandwidth)
    return Scenario(
        scenario.task_size * bits,
        scenario.cpu * cpu_unit,
        scenario.link_user,
        scenario.link_server,
        scenario.gain * gain_unit,
        scenario.local_cpu * cpu_unit,
        params,
    )
