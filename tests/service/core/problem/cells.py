"""Random small cells for the property tests (plain Python, seeded)."""

from __future__ import annotations

import math
import random

import torch

from service.core.problem.types import Batch, Params, Scenario, collate


def log_uniform(rng: random.Random, low: float, high: float) -> float:
    return math.exp(rng.uniform(math.log(low), math.log(high)))


def random_scenario(
    rng: random.Random,
    users: int,
    servers: int,
    density: float,
    local_share: float,
    params: Params | None = None,
    gain_range: tuple[float, float] = (1e-2, 10.0),
) -> Scenario:
    """Each pair is a link with probability ``density``; each user gets a local CPU with
    probability ``local_share``; a user left with neither gets a link to a random server."""
    gain = [
        [log_uniform(rng, *gain_range) if rng.random() < density else 0.0 for _ in range(servers)] for _ in range(users)
    ]
    local = [log_uniform(rng, 0.1, 5.0) if rng.random() < local_share else 0.0 for _ in range(users)]
    for i in range(users):
        if local[i] == 0.0 and not any(gain[i]):
            gain[i][rng.randrange(servers)] = log_uniform(rng, *gain_range)
    task = [log_uniform(rng, 0.1, 5.0) for _ in range(users)]
    cpu = [log_uniform(rng, 0.1, 5.0) for _ in range(servers)]
    return Scenario.from_dense(task, cpu, gain, params or Params(), local_cpu=local)


def random_params(rng: random.Random) -> Params:
    return Params(
        bandwidth=log_uniform(rng, 0.5, 5.0),
        noise_power=log_uniform(rng, 1e-2, 10.0),
        cycles_per_bit=log_uniform(rng, 0.5, 3.0),
        p_max=log_uniform(rng, 0.5, 3.0),
    )


def random_batch(
    seed: int,
    scenarios: int,
    max_users: int = 4,
    max_servers: int = 3,
    density: float | None = None,
    local_share: float | None = None,
) -> Batch:
    """A batch of random cells, sparse or dense, with or without local CPUs."""
    rng = random.Random(seed)
    cells = []
    for _ in range(scenarios):
        cells.append(
            random_scenario(
                rng,
                rng.randint(1, max_users),
                rng.randint(1, max_servers),
                rng.choice([0.4, 1.0]) if density is None else density,
                rng.choice([0.0, 0.5]) if local_share is None else local_share,
                random_params(rng),
            )
        )
    return collate(cells)


def random_shares(rng: random.Random, size: int, zero_share: float = 0.3) -> torch.Tensor:
    """[size] values in [0.05, 1] with about ``zero_share`` exact zeros."""
    return torch.tensor(
        [0.0 if rng.random() < zero_share else rng.uniform(0.05, 1.0) for _ in range(size)], dtype=torch.float64
    )
