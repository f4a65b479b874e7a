"""Seeded draws used by the families: every one takes an explicit ``torch.Generator``, so a
generator's state fixes the whole cell. Tensors are float64; ``shape`` () gives a 0-d tensor.
"""

from __future__ import annotations

import math

import torch


def uniform(generator: torch.Generator, low: float, high: float, shape: tuple[int, ...] = ()) -> torch.Tensor:
    """``shape`` draws from U[low, high)."""
    return low + (high - low) * torch.rand(shape, generator=generator, dtype=torch.float64)


def log_uniform(generator: torch.Generator, low: float, high: float, shape: tuple[int, ...] = ()) -> torch.Tensor:
    """``shape`` draws whose logarithm is uniform between log(low) and log(high) (low > 0)."""
    return torch.exp(uniform(generator, math.log(low), math.log(high), shape))


def scalar(generator: torch.Generator, low: float, high: float, log: bool = False) -> float:
    """One draw from U[low, high), or log-uniform with ``log``."""
    return float((log_uniform if log else uniform)(generator, low, high))


def integer(generator: torch.Generator, low: int, high: int) -> int:
    """One integer drawn uniformly from low..high, both included."""
    return int(torch.randint(low, high + 1, (), generator=generator))


def log_integer(generator: torch.Generator, low: int, high: int) -> int:
    """One integer in low..high whose logarithm is roughly uniform, so small and large sizes
    are drawn equally often per decade (low >= 1)."""
    value = math.floor(scalar(generator, low, high + 1, log=True))
    return min(max(value, low), high)


def chance(generator: torch.Generator, probability: float) -> bool:
    """True with ``probability``."""
    return float(torch.rand((), generator=generator, dtype=torch.float64)) < probability


def positive_unit(generator: torch.Generator, shape: tuple[int, ...]) -> torch.Tensor:
    """U(0, 1) draws bounded away from 0 (a task size, CPU or gain of exactly 0 is invalid)."""
    return torch.rand(shape, generator=generator, dtype=torch.float64).clamp(min=1e-6)
