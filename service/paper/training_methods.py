"""The paper's training-method comparison (Table III, Fig. 2): three ways to train one network.

A *policy* is LOGNN or the MLP, seen the same way: canonical-unit batch → per-link logits
→ the paper's softmax heads (:func:`service.paper.mlp.softmax_heads`). Each method
updates it differently:

- ``unsupervised``: the delay objective of the soft allocation itself, differentiated
  through the network (the paper's method), as log(delay / computing lower bound) so
  every cell weighs the same;
- ``supervised``: mean squared error to GA labels (offload, power / p_max, CPU / f_j),
  the labels computed once per training set by :func:`service.paper.ga.run_ga`;
- ``actor-critic``: the network is the actor; a critic MLP learns the log delay of
  exploratory allocations (actor logits plus Gaussian noise) and the actor descends the
  critic's estimate, never the objective itself.

Every epoch is timed (updates only; label generation is timed on its own) and followed
by an untimed evaluation of the exact mean delay of the feasible allocation
(:func:`service.core.problem.make_feasible` of the soft output) on the training and test sets,
which gives the convergence curves.
"""

from __future__ import annotations

import itertools
import time
from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, fields, replace

import torch
from torch import nn

from service.core.model import LOGNN, LinkOutputs
from service.core.postprocess import link_scores
from service.core.problem import (
    Allocation,
    Batch,
    Scenario,
    batch_mean_delay,
    collate,
    denormalise,
    make_feasible,
    normalise,
)
from service.core.training.loss import soft_allocation_loss
from service.paper.ga import GAConfig, run_ga
from service.paper.mlp import AllocationMLP, MLPConfig, mlp_scores, softmax_heads

METHODS = ("unsupervised", "supervised", "actor-critic")
LABEL_CHUNK = 16  # scenarios per GA call when labelling: bounds memory at B x population x N x M


@dataclass(frozen=True)
class Policy:
    """A network plus the function that gives its logits for a canonical batch."""

    name: str
    module: nn.Module
    scores: Callable[[Batch], LinkOutputs]


def lognn_policy(model: LOGNN) -> Policy:
    return Policy("LOGNN", model, lambda canonical: link_scores(model, canonical))


def mlp_policy(model: AllocationMLP) -> Policy:
    return Policy("MLP", model, lambda canonical: mlp_scores(model, canonical))


@dataclass(frozen=True)
class MethodConfig:
    """Knobs of one comparison run. The paper: Adam, lr 1e-4, 500 epochs, 2048 samples,
    batch 32; we default to a larger lr because we run far fewer epochs."""

    epochs: int = 20
    batch_size: int = 32
    learning_rate: float = 1e-3
    critic_learning_rate: float = 1e-3
    exploration: float = 0.5
    critic_samples: int = 4
    label_ga: GAConfig = GAConfig()
    seed: int = 0


@dataclass(frozen=True)
class EpochRecord:
    epoch: int
    seconds: float
    loss: float
    train_delay: float
    test_delay: float


@dataclass
class TrainingRun:
    """One network trained one way: per-epoch timing, loss and delays (epoch 0 = untrained)."""

    policy: str
    method: str
    label_seconds: float = 0.0
    epochs: list[EpochRecord] = field(default_factory=list)

    @property
    def seconds_per_epoch(self) -> float:
        timed = sorted(record.seconds for record in self.epochs if record.epoch > 0)
        return timed[len(timed) // 2] if timed else 0.0

    @property
    def training_seconds(self) -> float:
        return sum(record.seconds for record in self.epochs) + self.label_seconds


def feasible_mean_delay(policy: Policy, batch: Batch) -> torch.Tensor:
    """[B] exact mean delay of the policy's repaired softmax allocation, in the batch's units."""
    canonical, scale = normalise(batch)
    with torch.no_grad():
        soft = softmax_heads(canonical, policy.scores(canonical))
    allocation = denormalise(make_feasible(canonical, soft.offload, soft.power, soft.cpu_share), scale)
    return batch_mean_delay(batch, allocation)


def ga_labels(batch: Batch, config: GAConfig, seed: int) -> Allocation:
    """GA allocations of a raw batch as unit-free proportions: offload, power / p_max, CPU / f_j."""
    parts = []
    for start in range(0, batch.size, LABEL_CHUNK):
        chunk = _subset(batch, torch.arange(start, min(start + LABEL_CHUNK, batch.size)))
        parts.append(run_ga(chunk, config, seed + start).allocation)
    offload, power, cpu = (torch.cat(tensors) for tensors in zip(*((a.offload, a.power, a.cpu_share) for a in parts)))
    return Allocation(offload, power / batch.p_max.reshape(-1, 1, 1), cpu / batch.cpu.unsqueeze(-2).clamp(min=1e-300))


class Critic(nn.Module):
    """Fixed-size MLP: cell (d, f, h) and allocation proportions (x, p / p_max, f / f_j),
    flattened → [B] estimated log(mean delay / computing lower bound)."""

    def __init__(self, users: int, servers: int, hidden: int = 64, layers: int = 4) -> None:
        super().__init__()
        inputs = users + servers + 4 * users * servers
        widths = [inputs] + [hidden] * (layers - 1)
        blocks = []
        for width_in, width_out in itertools.pairwise(widths):
            blocks += [nn.Linear(width_in, width_out), nn.ReLU()]
        self.body = nn.Sequential(*blocks, nn.Linear(hidden, 1))

    def forward(self, canonical: Batch, allocation: Allocation) -> torch.Tensor:
        power = allocation.power / canonical.p_max.reshape(-1, 1, 1)
        cpu = allocation.cpu_share / canonical.cpu.unsqueeze(-2).clamp(min=1e-30)
        features = torch.cat(
            [canonical.task_size, canonical.cpu]
            + [t.flatten(1) for t in (canonical.gain, allocation.offload, power, cpu)],
            dim=-1,
        )
        return self.body(features.float()).squeeze(-1)


class _Method(ABC):
    """One update rule; ``step`` takes a canonical minibatch and its indices in the training set."""

    def __init__(self, policy: Policy, config: MethodConfig) -> None:
        self.policy = policy
        self.optimizer = torch.optim.Adam(policy.module.parameters(), lr=config.learning_rate)

    @abstractmethod
    def step(self, canonical: Batch, index: torch.Tensor) -> float:
        """One update; returns the minibatch loss."""

    def _descend(self, loss: torch.Tensor) -> float:
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.policy.module.parameters(), 1.0)
        self.optimizer.step()
        return float(loss.detach())


class _Unsupervised(_Method):
    def step(self, canonical: Batch, index: torch.Tensor) -> float:
        return self._descend(
            soft_allocation_loss(canonical, softmax_heads(canonical, self.policy.scores(canonical))).mean()
        )


class _Supervised(_Method):
    def __init__(self, policy: Policy, config: MethodConfig, labels: Allocation) -> None:
        super().__init__(policy, config)
        self.labels = labels

    def step(self, canonical: Batch, index: torch.Tensor) -> float:
        soft = softmax_heads(canonical, self.policy.scores(canonical))
        mask = canonical.link_mask
        predicted = (
            soft.offload,
            soft.power / canonical.p_max.reshape(-1, 1, 1),
            soft.cpu_share / canonical.cpu.unsqueeze(-2).clamp(min=1e-30),
        )
        target = (self.labels.offload[index], self.labels.power[index], self.labels.cpu_share[index])
        loss = sum(((p - t).square() * mask).sum() for p, t in zip(predicted, target)) / mask.sum()
        return self._descend(loss)


class _ActorCritic(_Method):
    def __init__(self, policy: Policy, config: MethodConfig, users: int, servers: int) -> None:
        super().__init__(policy, config)
        self.critic = Critic(users, servers)
        self.critic_optimizer = torch.optim.Adam(self.critic.parameters(), lr=config.critic_learning_rate)
        self.exploration = config.exploration
        self.critic_samples = config.critic_samples
        self.generator = torch.Generator().manual_seed(config.seed)

    def step(self, canonical: Batch, index: torch.Tensor) -> float:
        # The critic sees the actor's own allocation and noisy neighbours of it, so its
        # estimate (and gradient) is fitted where the actor is about to move.
        copies = self.critic_samples
        repeated = replace(
            canonical,
            **{
                f.name: getattr(canonical, f.name).repeat(copies, *([1] * (getattr(canonical, f.name).dim() - 1)))
                for f in fields(Batch)
            },
        )
        with torch.no_grad():
            scores = self.policy.scores(canonical)
            scale = torch.full((copies, canonical.size, 1, 1), self.exploration)
            scale[0] = 0.0
            noisy = LinkOutputs(
                *(
                    (
                        s.repeat(copies, 1, 1).reshape(copies, *s.shape)
                        + scale * torch.randn((copies, *s.shape), generator=self.generator)
                    ).reshape(-1, *s.shape[1:])
                    for s in scores
                )
            )
            explored = softmax_heads(repeated, noisy)
            reward = soft_allocation_loss(repeated, explored)
        critic_loss = (self.critic(repeated, explored) - reward.float()).square().mean()
        self.critic_optimizer.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_optimizer.step()
        estimate = self.critic(canonical, softmax_heads(canonical, self.policy.scores(canonical))).mean()
        return self._descend(estimate)


def _subset(batch: Batch, index: torch.Tensor) -> Batch:
    return replace(batch, **{f.name: getattr(batch, f.name)[index] for f in fields(Batch)})


def train(
    policy: Policy,
    method: str,
    train_set: Sequence[Scenario],
    test_set: Sequence[Scenario],
    config: MethodConfig = MethodConfig(),
    evaluate: bool = True,
) -> TrainingRun:
    """Train ``policy`` in place with ``method`` on cells of one size; see the module docstring.

    With ``evaluate`` False only the loss is recorded (delays are NaN), so a timed training
    run (MLP(TR)) pays for nothing but its updates.
    """
    if method not in METHODS:
        raise ValueError(f"unknown training method {method!r}; expected one of {METHODS}")
    torch.manual_seed(config.seed)
    train_batch = collate(list(train_set))
    test_batch = collate(list(test_set)) if test_set else None
    canonical, _ = normalise(train_batch)
    run = TrainingRun(policy.name, method)
    updater = _updater(policy, method, config, train_batch, run)
    generator = torch.Generator().manual_seed(config.seed)
    run.epochs.append(_record(policy, 0, 0.0, float("nan"), train_batch, test_batch, evaluate))
    for epoch in range(1, config.epochs + 1):
        policy.module.train()
        started = time.perf_counter()
        order = torch.randperm(train_batch.size, generator=generator)
        losses = [updater.step(_subset(canonical, index), index) for index in order.split(config.batch_size)]
        seconds = time.perf_counter() - started
        run.epochs.append(_record(policy, epoch, seconds, sum(losses) / len(losses), train_batch, test_batch, evaluate))
    policy.module.eval()
    return run


def _updater(policy: Policy, method: str, config: MethodConfig, train_batch: Batch, run: TrainingRun) -> _Method:
    if method == "unsupervised":
        return _Unsupervised(policy, config)
    if method == "supervised":
        started = time.perf_counter()
        labels = ga_labels(train_batch, config.label_ga, config.seed)
        run.label_seconds = time.perf_counter() - started
        return _Supervised(policy, config, labels)
    users, servers = train_batch.gain.shape[1:]
    return _ActorCritic(policy, config, users, servers)


def _record(
    policy: Policy,
    epoch: int,
    seconds: float,
    loss: float,
    train_batch: Batch,
    test_batch: Batch | None,
    evaluate: bool,
) -> EpochRecord:
    if not evaluate:
        return EpochRecord(epoch, seconds, loss, float("nan"), float("nan"))
    policy.module.eval()
    train_delay = float(feasible_mean_delay(policy, train_batch).mean())
    test_delay = float(feasible_mean_delay(policy, test_batch).mean()) if test_batch is not None else float("nan")
    return EpochRecord(epoch, seconds, loss, train_delay, test_delay)


def train_mlp(
    users: int,
    servers: int,
    train_set: Sequence[Scenario],
    config: MethodConfig = MethodConfig(),
) -> tuple[AllocationMLP, TrainingRun]:
    """A fresh MLP for ``users`` x ``servers`` cells, trained unsupervised (MLP(TR) / MLP(DI))."""
    torch.manual_seed(config.seed)
    model = AllocationMLP(MLPConfig(users, servers))
    run = train(mlp_policy(model), "unsupervised", train_set, (), config, evaluate=False)
    return model, run
