"""Radio physics of the spatial families, in SI units: path loss, shadowing, thermal noise.

Distances are in metres, carrier frequencies ``fc`` in GHz, losses in dB. A link's linear
channel gain is ``g = 10^(-(PL + X) / 10)`` with ``X ~ N(0, sigma_SF^2)`` dB of log-normal
shadowing, one independent draw per link, and 0 dBi antennas at both ends.

Path-loss models (``d2`` horizontal, ``d3`` 3-D distance, heights ``h_BS`` and ``h_UT`` = 1.5 m):

- ``log-distance``: ``PL = FSPL(1 m) + 10 n log10(d3 / 1 m)``, with
  ``FSPL(1 m) = 32.45 + 20 log10(fc)`` (free space up to 1 m) and exponent ``n``.
- ``umi-street-canyon`` (3GPP TR 38.901 Table 7.4.1-1, h_BS = 10 m) and ``uma``
  (h_BS = 25 m), with the breakpoint ``d_BP = 4 (h_BS - 1)(h_UT - 1) fc / c``:

  - UMi LOS: ``32.4 + 21 log10(d3) + 20 log10(fc)`` up to d_BP, beyond it
    ``32.4 + 40 log10(d3) + 20 log10(fc) - 9.5 log10(d_BP^2 + (h_BS - h_UT)^2)``;
  - UMi NLOS: ``max(LOS, 22.4 + 35.3 log10(d3) + 21.3 log10(fc))``;
  - UMa LOS: ``28.0 + 22 log10(d3) + 20 log10(fc)`` up to d_BP, beyond it
    ``28.0 + 40 log10(d3) + 20 log10(fc) - 9 log10(d_BP^2 + (h_BS - h_UT)^2)``;
  - UMa NLOS: ``max(LOS, 13.54 + 39.08 log10(d3) + 20 log10(fc))``;
  - each link is LOS with the TR 38.901 Table 7.4.2-1 probability
    ``P = 1`` for d2 <= 18 m, else ``18 / d2 + exp(-d2 / D) (1 - 18 / d2)`` with D = 36 m
    (UMi) or 63 m (UMa; its height term vanishes for h_UT <= 13 m);
  - d2 is clamped to >= 10 m (the models' lower validity bound); beyond their 5 km upper
    bound the formulas are extrapolated.

Thermal noise over the band: ``sigma2 = 10^((-174 + 10 log10(B) + NF) / 10) mW``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from . import sampling

SPEED_OF_LIGHT_MPS = 299_792_458.0
THERMAL_NOISE_DBM_PER_HZ = -174.0
USER_HEIGHT_M = 1.5
# TR 38.901's effective environment height, subtracted from both antenna heights at the breakpoint.
ENVIRONMENT_HEIGHT_M = 1.0
MIN_3GPP_DISTANCE_M = 10.0

LOG_DISTANCE, UMI, UMA = "log-distance", "umi-street-canyon", "uma"
MODELS = (LOG_DISTANCE, UMI, UMA)
STANDARD_HEIGHT_M = {UMI: 10.0, UMA: 25.0}
LOS_DECAY_M = {UMI: 36.0, UMA: 63.0}


def free_space_loss_db(distance_m: torch.Tensor, carrier_ghz: float) -> torch.Tensor:
    """[...] → [...]: 20 log10(4 pi d fc / c), i.e. 32.45 + 20 log10(fc) + 20 log10(d)."""
    return 32.45 + 20 * math.log10(carrier_ghz) + 20 * torch.log10(distance_m)


def log_distance_loss_db(distance_m: torch.Tensor, carrier_ghz: float, exponent: float) -> torch.Tensor:
    """[...] → [...]: free space to 1 m, then ``exponent`` x 10 dB per decade of distance."""
    return free_space_loss_db(torch.ones(()), carrier_ghz) + 10 * exponent * torch.log10(distance_m.clamp(min=1.0))


def breakpoint_m(server_height_m: float, carrier_ghz: float) -> float:
    """TR 38.901's breakpoint distance d'_BP = 4 h'_BS h'_UT fc / c (metres)."""
    return (
        4
        * (server_height_m - ENVIRONMENT_HEIGHT_M)
        * (USER_HEIGHT_M - ENVIRONMENT_HEIGHT_M)
        * carrier_ghz
        * 1e9
        / SPEED_OF_LIGHT_MPS
    )


def los_loss_db(
    model: str, horizontal_m: torch.Tensor, distance_m: torch.Tensor, carrier_ghz: float, server_height_m: float
) -> torch.Tensor:
    """[...] → [...]: the UMi or UMa LOS path loss (two slopes around the breakpoint)."""
    intercept, near_slope, far_term = (32.4, 21.0, 9.5) if model == UMI else (28.0, 22.0, 9.0)
    bp = breakpoint_m(server_height_m, carrier_ghz)
    frequency = 20 * math.log10(carrier_ghz)
    near = intercept + near_slope * torch.log10(distance_m) + frequency
    far = (
        intercept
        + 40 * torch.log10(distance_m)
        + frequency
        - far_term * math.log10(bp**2 + (server_height_m - USER_HEIGHT_M) ** 2)
    )
    return torch.where(horizontal_m <= bp, near, far)


def nlos_loss_db(model: str, distance_m: torch.Tensor, carrier_ghz: float) -> torch.Tensor:
    """[...] → [...]: the UMi or UMa NLOS formula before taking the max with LOS (h_UT = 1.5 m)."""
    if model == UMI:
        return 22.4 + 35.3 * torch.log10(distance_m) + 21.3 * math.log10(carrier_ghz)
    return 13.54 + 39.08 * torch.log10(distance_m) + 20 * math.log10(carrier_ghz)


def los_probability(model: str, horizontal_m: torch.Tensor) -> torch.Tensor:
    """[...] → [...]: TR 38.901's LOS probability for UMi or UMa at ground-level users."""
    near = 18.0 / horizontal_m.clamp(min=18.0)
    return near + torch.exp(-horizontal_m / LOS_DECAY_M[model]) * (1 - near)


def thermal_noise_w(bandwidth_hz: float, noise_figure_db: float) -> float:
    """Noise power (W) over the band: -174 dBm/Hz + 10 log10(B) + NF."""
    dbm = THERMAL_NOISE_DBM_PER_HZ + 10 * math.log10(bandwidth_hz) + noise_figure_db
    return 10 ** (dbm / 10) / 1000


@dataclass(frozen=True)
class RadioRanges:
    """Where each cell's radio draw comes from (SI units; log-uniform where the span is wide)."""

    models: tuple[str, ...] = MODELS
    carrier_ghz: tuple[float, float] = (0.7, 6.0)
    exponent: tuple[float, float] = (2.0, 4.0)
    log_distance_height_m: tuple[float, float] = (5.0, 100.0)
    shadowing_db: tuple[float, float] = (4.0, 10.0)
    bandwidth_hz: tuple[float, float] = (1e5, 2e7)
    noise_figure_db: tuple[float, float] = (5.0, 9.0)
    p_max_w: tuple[float, float] = (0.05, 1.0)


@dataclass(frozen=True)
class Radio:
    """One cell's radio physics: path-loss model and its constants, shadowing, band and power."""

    model: str
    carrier_ghz: float
    exponent: float
    server_height_m: float
    shadowing_db: float
    bandwidth_hz: float
    noise_figure_db: float
    p_max_w: float

    @classmethod
    def draw(cls, ranges: RadioRanges, generator: torch.Generator) -> Radio:
        """A cell's physics: model uniform over ``ranges.models``, then each constant from its range
        (carrier, height, band and power log-uniform; exponent, shadowing, noise figure uniform)."""
        model = ranges.models[sampling.integer(generator, 0, len(ranges.models) - 1)]
        height = sampling.scalar(generator, *ranges.log_distance_height_m, log=True)
        return cls(
            model=model,
            carrier_ghz=sampling.scalar(generator, *ranges.carrier_ghz, log=True),
            exponent=sampling.scalar(generator, *ranges.exponent),
            server_height_m=STANDARD_HEIGHT_M.get(model, height),
            shadowing_db=sampling.scalar(generator, *ranges.shadowing_db),
            bandwidth_hz=sampling.scalar(generator, *ranges.bandwidth_hz, log=True),
            noise_figure_db=sampling.scalar(generator, *ranges.noise_figure_db),
            p_max_w=sampling.scalar(generator, *ranges.p_max_w, log=True),
        )

    @property
    def noise_w(self) -> float:
        return thermal_noise_w(self.bandwidth_hz, self.noise_figure_db)

    def path_loss_db(self, horizontal_m: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        """[N, M] horizontal distances → [N, M] path loss without shadowing (3GPP models draw
        each link's LOS state from the generator)."""
        if self.model == LOG_DISTANCE:
            return log_distance_loss_db(self._distance(horizontal_m), self.carrier_ghz, self.exponent)
        horizontal = horizontal_m.clamp(min=MIN_3GPP_DISTANCE_M)
        distance = self._distance(horizontal)
        los = los_loss_db(self.model, horizontal, distance, self.carrier_ghz, self.server_height_m)
        nlos = torch.maximum(los, nlos_loss_db(self.model, distance, self.carrier_ghz))
        is_los = torch.rand(horizontal.shape, generator=generator, dtype=torch.float64) < los_probability(
            self.model, horizontal
        )
        return torch.where(is_los, los, nlos)

    def gain(self, horizontal_m: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        """[N, M] horizontal distances → [N, M] linear gains with log-normal shadowing."""
        loss = self.path_loss_db(horizontal_m, generator)
        shadowing = self.shadowing_db * torch.randn(loss.shape, generator=generator, dtype=torch.float64)
        return torch.pow(10.0, -(loss + shadowing) / 10)

    def _distance(self, horizontal_m: torch.Tensor) -> torch.Tensor:
        return torch.hypot(horizontal_m, torch.tensor(self.server_height_m - USER_HEIGHT_M, dtype=torch.float64))
