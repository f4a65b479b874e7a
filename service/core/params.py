"""A cell's physical constants, as plain floats: the request schema (:mod:`service.api.schemas`)
takes its defaults from here without importing torch."""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class Params:
    """Physical constants of one cell, with the paper's defaults.

    ``bandwidth`` b (Hz) is each server's own band; ``noise_power`` sigma2 (W) is the noise
    over that whole band; ``cycles_per_bit`` c converts task bits to CPU cycles; ``p_max``
    (W) caps each user's total transmit power over all its links.
    """

    bandwidth: float = 1.0
    noise_power: float = 1e-9
    cycles_per_bit: float = 1.0
    p_max: float = 1.0

    def __post_init__(self) -> None:
        for name in ("bandwidth", "noise_power", "cycles_per_bit", "p_max"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"params.{name} must be finite and > 0, got {value}")
