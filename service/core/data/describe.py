"""Statistics of one cell, to see which regime a family covers (benchmarks, docs, tests)."""

from __future__ import annotations

import math

import torch

from service.core.problem.segment import segment_argmax, segment_max, segment_sum
from service.core.problem.types import Scenario

SNR_PERCENTILES = (5, 25, 50, 75, 95)
# Within this many dB of the noise, interference and noise matter alike: the cell is "mixed".
MIXED_BAND_DB = 3.0
# Floor of every dB value, so a ratio of 0 (a server with a single user) stays finite.
FLOOR_DB = -300.0


def to_db(ratio: torch.Tensor) -> torch.Tensor:
    """[...] → [...]: 10 log10(ratio), floored at FLOOR_DB."""
    return 10 * torch.log10(ratio.clamp(min=10 ** (FLOOR_DB / 10)))


def median(values: torch.Tensor) -> float:
    """[K] → the median, halfway between the middle two for even K (torch.median takes the lower)."""
    return float(torch.quantile(values, 0.5))


def describe(scenario: Scenario) -> dict[str, float | int | str]:
    """Sizes, link density, SNR = g p_max / sigma2 percentiles (dB), the fraction of links below
    0 dB, the median user's best-link SNR, each user's best-to-worst link spread (dB), the CPU
    span (decades), the local-CPU share and the regime (see :func:`interference_to_noise_db`).
    Linear in links."""
    n, m, e = scenario.num_users, scenario.num_servers, scenario.num_links
    links_per_user = torch.bincount(scenario.link_user, minlength=n)
    stats: dict[str, float | int | str] = {
        "num_users": n,
        "num_servers": m,
        "num_links": e,
        "link_density": e / (n * m),
        "links_per_user_mean": e / n,
        "links_per_user_max": int(links_per_user.max()) if n else 0,
        "users_per_server": n / m,
        "cpu_decades": math.log10(float(scenario.cpu.max() / scenario.cpu.min())),
        "local_fraction": float((scenario.local_cpu > 0).double().mean()),
    }
    if e == 0:
        return stats | {"regime": "no links"}
    snr_db = to_db(scenario.gain * scenario.params.p_max / scenario.params.noise_power)
    levels = torch.tensor([p / 100 for p in SNR_PERCENTILES], dtype=torch.float64)
    for p, value in zip(SNR_PERCENTILES, torch.quantile(snr_db, levels).tolist()):
        stats[f"snr_db_p{p}"] = value
    stats["snr_below_0db_fraction"] = float((snr_db < 0).double().mean())
    linked = links_per_user > 0
    best = segment_max(snr_db, scenario.link_user, n)[linked]
    worst = -segment_max(-snr_db, scenario.link_user, n)[linked]
    stats["best_snr_db_median"] = median(best)
    stats["spread_db_median"] = median(best - worst)
    stats["spread_db_max"] = float((best - worst).max())
    inr_db = interference_to_noise_db(scenario)
    stats["inr_db_median"] = inr_db
    stats["regime"] = (
        "interference-limited" if inr_db > MIXED_BAND_DB else "noise-limited" if inr_db < -MIXED_BAND_DB else "mixed"
    )
    return stats


def interference_to_noise_db(scenario: Scenario) -> float:
    """Median over linked users of I_i / sigma2 (dB) when every user sends at p_max on its
    best-gain link: I_i is the power the other users sending to the same server deliver there.
    Above 0 dB the cell is interference-limited, below noise-limited."""
    n, m = scenario.num_users, scenario.num_servers
    best = segment_argmax(scenario.gain, scenario.link_user, n)
    best = best[best >= 0]
    received = scenario.params.p_max * scenario.gain[best]
    server = scenario.link_server[best]
    interference = segment_sum(received, server, m)[server] - received
    return median(to_db(interference.clamp(min=0) / scenario.params.noise_power))
