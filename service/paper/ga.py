"""The paper's genetic algorithm (GA) baseline, vectorised in torch over the whole population.

A chromosome holds three genes in [0, 1] per link: offload weight x, power weight p and
CPU weight f. It decodes to an allocation the way the paper's softmax heads do: x and p
are normalised over each user's links (p then scaled to p_max), f over each server's
links (scaled to the server's CPU), and :func:`service.core.problem.make_feasible` turns that
into an exactly feasible allocation with the given CPU shares. Fitness is therefore the
exact objective of SPEC section 1.

One generation, with the paper's rates (population 200, 500 generations, retain 0.4,
mutation 0.2, random selection 0.1):

- the best ``retain`` fraction survives as parents, and every other individual joins
  them with probability ``random_selection`` (diversity);
- each parent but the best is mutated with probability ``mutation``: one gene moves by
  Michalewicz's non-uniform step, which shrinks as the generations run out;
- children of two random parents (single-point crossover over the flattened genes)
  fill the population back up.

The paper does not name its crossover; single-point is the classic choice for this
retain / random-select / mutate scheme. Keeping the best parent unmutated makes the best
fitness monotone, so the GA never returns worse than its initial population.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, fields, replace

import torch

from service.core.problem import Allocation, Batch, Scenario, make_feasible, user_delays

GENES = 3  # offload, power, cpu per link


@dataclass(frozen=True)
class GAConfig:
    """The paper's GA hyper-parameters (Table II); ``shape`` is the non-uniform mutation's b."""

    population: int = 200
    generations: int = 500
    retain: float = 0.4
    mutation: float = 0.2
    random_selection: float = 0.1
    shape: float = 2.0


@dataclass(frozen=True)
class GAResult:
    """Best allocation per scenario ([B, N, M] each) and the best mean delay per generation."""

    allocation: Allocation
    best_delay: torch.Tensor  # [B]
    history: torch.Tensor  # [generations + 1, B]: best mean delay, initial population first


def decode(batch: Batch, genes: torch.Tensor) -> Allocation:
    """[B, N, M, 3] genes of one individual per scenario → feasible allocation [B, N, M]."""
    present = batch.link_mask
    weights = genes * present.unsqueeze(-1)
    offload, power, cpu = weights.unbind(-1)
    power = power / power.sum(-1, keepdim=True).clamp(min=1e-300) * batch.p_max.reshape(-1, 1, 1)
    cpu = cpu / cpu.sum(-2, keepdim=True).clamp(min=1e-300) * batch.cpu.unsqueeze(-2)
    return make_feasible(batch, offload, power, cpu)


def fitness(repeated: Batch, genes: torch.Tensor) -> torch.Tensor:
    """Genes [B, P, N, M, 3] → [B, P] exact mean delay of every individual (non-finite → inf).

    ``repeated`` is the batch with each scenario repeated P times in a row (:func:`_repeat`).
    """
    scenarios, population = genes.shape[:2]
    allocation = decode(repeated, genes.reshape(scenarios * population, *genes.shape[2:]))
    delay = user_delays(repeated, allocation).mean().reshape(scenarios, population)
    return torch.nan_to_num(delay, nan=torch.inf)


def _repeat(batch: Batch, copies: int) -> Batch:
    """Each scenario repeated ``copies`` times in a row: [B] → [B * copies]."""
    return replace(batch, **{f.name: getattr(batch, f.name).repeat_interleave(copies, dim=0) for f in fields(Batch)})


def _non_uniform_step(genes: torch.Tensor, progress: float, shape: float, generator: torch.Generator) -> torch.Tensor:
    """Michalewicz's non-uniform mutation of each gene towards 0 or 1 by a random amount
    y (1 - r^((1 - t/T)^b)), which shrinks to 0 as the run ends (``progress`` = t/T)."""
    r = torch.rand(genes.shape, generator=generator, dtype=genes.dtype)
    up = torch.rand(genes.shape, generator=generator) < 0.5
    room = torch.where(up, 1.0 - genes, genes)
    step = room * (1.0 - r.pow((1.0 - progress) ** shape))
    return torch.where(up, genes + step, genes - step).clamp(0.0, 1.0)


def _next_generation(
    genes: torch.Tensor, delay: torch.Tensor, config: GAConfig, progress: float, generator: torch.Generator
) -> torch.Tensor:
    """Selection, mutation and crossover: population [B, P, L] with delays [B, P] → [B, P, L].

    Survivors come first in rank order, so index 0 is always the best individual so far.
    """
    scenarios, population, length = genes.shape
    retained = max(2, round(config.retain * population))
    rank = delay.argsort(dim=1)
    # Survivors: the retained elite, plus lucky others; each scenario keeps its own pool.
    lucky = torch.rand(scenarios, population, generator=generator) < config.random_selection
    lucky[:, :retained] = True
    pool_size = lucky.sum(1)
    # Parents first in rank order, the rest after: a stable sort on "not a survivor".
    survivors_first = rank.gather(1, (~lucky).to(torch.int8).argsort(dim=1, stable=True))
    parents = genes.gather(1, survivors_first.unsqueeze(-1).expand_as(genes))
    is_parent = torch.arange(population).unsqueeze(0) < pool_size.unsqueeze(1)

    mutate = torch.rand(scenarios, population, generator=generator) < config.mutation
    mutate[:, 0] = False  # the best parent survives unchanged
    mutate &= is_parent
    position = torch.randint(length, (scenarios, population, 1), generator=generator)
    gene = parents.gather(2, position)
    moved = torch.where(mutate.unsqueeze(-1), _non_uniform_step(gene, progress, config.shape, generator), gene)
    parents = parents.scatter(2, position, moved)

    # Children of two random parents from each scenario's pool fill the remaining slots.
    pick = torch.rand(scenarios, population, 2, generator=generator)
    chosen = (pick * pool_size.reshape(-1, 1, 1)).long().clamp(max=population - 1)
    mother = parents.gather(1, chosen[..., 0:1].expand(-1, -1, length))
    father = parents.gather(1, chosen[..., 1:2].expand(-1, -1, length))
    cut = torch.randint(1, max(length, 2), (scenarios, population, 1), generator=generator)
    children = torch.where(torch.arange(length) < cut, mother, father)
    return torch.where(is_parent.unsqueeze(-1), parents, children)


def run_ga(batch: Batch, config: GAConfig = GAConfig(), seed: int = 0, time_budget_s: float | None = None) -> GAResult:
    """Evolve one population per scenario of ``batch``; deterministic per seed when no time
    budget cuts it short (a budget stops after the generation that crosses it)."""
    started = time.perf_counter()
    generator = torch.Generator().manual_seed(seed)
    scenarios, users, servers = batch.gain.shape
    shape = (scenarios, config.population, users, servers, GENES)
    repeated = _repeat(batch, config.population)
    genes = torch.rand(scenarios, config.population, users * servers * GENES, generator=generator, dtype=torch.float64)
    delay = fitness(repeated, genes.reshape(shape))
    history = [delay.min(1).values]
    for generation in range(config.generations):
        if time_budget_s is not None and time.perf_counter() - started > time_budget_s:
            break
        genes = _next_generation(genes, delay, config, generation / config.generations, generator)
        delay = fitness(repeated, genes.reshape(shape))
        history.append(delay.min(1).values)
    best_delay, best = delay.min(1)
    best_genes = genes[torch.arange(scenarios), best].reshape(scenarios, users, servers, GENES)
    return GAResult(decode(batch, best_genes), best_delay, torch.stack(history))


def ga_allocation(
    scenario: Scenario, config: GAConfig = GAConfig(), seed: int = 0, time_budget_s: float | None = None
) -> Allocation:
    """The GA's best allocation of one scenario, in the scenario's units ([N, M])."""
    batch = scenario.as_batch()
    result = run_ga(batch, config, seed, time_budget_s)
    return result.allocation.scenario(batch, 0)
