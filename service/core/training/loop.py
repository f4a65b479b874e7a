"""One unsupervised trainer for pretraining and fine-tuning: :func:`fit` with callbacks.

The loss is the delay objective itself (:mod:`.loss`). :func:`fit` is one loop with callbacks for
progress, evaluation, checkpointing and stopping; ``lognn train`` and the service's fine-tune jobs
both call it. Evaluation runs under ``torch.no_grad()`` with explicit ``eval()``/``train()``.
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from typing import cast

import torch

from service.core.evaluation import model_figures
from service.core.model import LOGNN
from service.core.problem import Batch, Scenario, collate

from .config import TrainConfig
from .distributed import ProcessGroup, World, combine_means, rank_config, rank_seed, resume_generator_state, shard
from .loss import training_loss


class Callback:
    """Hooks of :func:`fit`; every method is a no-op unless overridden."""

    def on_start(self, state: TrainingState) -> None:
        """Called once before the first step, with the live training state."""

    def on_step(self, step: int, total: int, loss: float) -> None:
        """After optimiser step ``step`` (1-based) of ``total``."""

    def on_evaluate(self, step: int, metrics: dict[str, float]) -> None:
        """After each evaluation on the validation set."""

    def should_stop(self) -> bool:
        return False

    def on_end(self, state: TrainingState) -> None:
        """Called once after the last step."""


@dataclass
class TrainingState:
    """What a checkpoint holds, so a run resumes where it stopped."""

    model: LOGNN
    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LRScheduler
    generator: torch.Generator
    step: int = 0
    elapsed_s: float = 0.0
    best_metrics: dict = field(default_factory=dict)
    best_state: dict = field(default_factory=dict)
    history: list = field(default_factory=list)
    # Under data parallelism: every rank's generator state, gathered at each evaluation, so a
    # resumed run of the same size continues every rank's own stream.
    rank_generators: list = field(default_factory=list)

    def to_checkpoint(self, config: TrainConfig) -> dict:
        return {
            "config": self.model.config.to_dict(),
            "train_config": asdict(config),
            "state_dict": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "generator": self.generator.get_state(),
            "step": self.step,
            "elapsed_s": self.elapsed_s,
            "best_metrics": self.best_metrics,
            "best_state": self.best_state,
            "history": self.history,
            "rank_generators": self.rank_generators,
        }

    def restore(self, checkpoint: dict, world: World = World()) -> None:
        """Load ``checkpoint`` into this state; every rank of ``world`` loads the same file and
        takes its own data stream from it (:func:`.distributed.resume_generator_state`)."""
        self.model.load_state_dict(checkpoint["state_dict"])
        self.optimizer.load_state_dict(checkpoint["optimizer"])
        self.scheduler.load_state_dict(checkpoint["scheduler"])
        self.step = int(checkpoint["step"])
        generator_state = resume_generator_state(checkpoint, world)
        if generator_state is not None:
            self.generator.set_state(generator_state)
        else:
            # A rank the checkpoint has no stream for: a fresh one, away from its first steps'.
            self.generator.manual_seed(self.generator.initial_seed() + self.step)
        self.elapsed_s = float(checkpoint.get("elapsed_s", 0.0))
        self.best_metrics = dict(checkpoint["best_metrics"])
        self.best_state = dict(checkpoint["best_state"])
        self.history = list(checkpoint["history"])
        self.rank_generators = list(checkpoint.get("rank_generators", []))


@dataclass
class FitResult:
    best_state: dict
    best_metrics: dict
    history: list[dict]


def validation_metrics(model: LOGNN, scenarios: Sequence[Scenario], config: TrainConfig) -> dict[str, float]:
    """Held-out relaxed loss, exact mean delay and scale-free score
    (:func:`service.core.evaluation.log_ratio_score`) of the model's own answers."""
    was_training = model.training
    model.eval()
    try:
        with torch.no_grad():
            losses = [float(training_loss(model, collate([s]), config)) for s in scenarios]
        figures = model_figures(model, scenarios, config.eval_pipeline)
    finally:
        model.train(was_training)
    return {"loss": sum(losses) / len(losses), "mean_delay": figures.mean_delay, "score": figures.score}


@dataclass(frozen=True)
class WeightedCells:
    """One step's cells with each one's share of the step's loss (the shares sum to 1)."""

    cells: list[Scenario]
    weights: list[float]


Sampler = Callable[[torch.Generator], list[Scenario] | WeightedCells]


def fit(
    model: LOGNN,
    train: Sequence[Scenario] | Sampler,
    config: TrainConfig,
    validation: Sequence[Scenario] = (),
    callbacks: Sequence[Callback] = (),
    resume: dict | None = None,
    group: ProcessGroup | None = None,
) -> FitResult:
    """Train ``model`` in place by minimising the delay objective; keep the best validation model.

    ``train`` is a fixed list of scenarios (batches of ``batch_size`` are sampled from it)
    or a sampler called with the run's generator, each call returning one batch (its cells
    weigh alike, or as a :class:`WeightedCells` says). Without validation scenarios the last
    model counts as the best. ``resume`` is a checkpoint written by :class:`Checkpointing`.
    ``config.anchor_weight`` pulls the weights toward those ``model`` has when ``fit`` is
    called; ``config.patience`` stops a run whose validation score has stopped improving.

    With a ``group`` of several processes (:mod:`.distributed`) the run is data-parallel and
    every rank calls ``fit`` alike: the model is wrapped in DistributedDataParallel, a list
    ``train`` is dealt out by rank and each rank draws its share of a step from it (the
    ``batch_size`` of :func:`.distributed.rank_config`), a sampler must already draw this
    rank's share (build it from that config), each rank's stream has its own seed, the logged loss
    is the ranks' mean, the validation set is split between the ranks and its figures
    combined, and the ranks agree on stopping. Every rank returns the same result.
    """
    group = group or ProcessGroup(World())
    world = group.world
    torch.manual_seed(config.seed)
    generator = torch.Generator().manual_seed(rank_seed(config.seed, world))
    network = cast(LOGNN, group.wrap(model))
    optimizer = torch.optim.Adam(model.parameters(), lr=config.learning_rate)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, _cosine(config))
    state = TrainingState(model, optimizer, scheduler, generator)
    anchor = [p.detach().clone() for p in model.parameters()] if config.anchor_weight > 0 else None
    if resume is not None:
        state.restore(resume, world)
    for callback in callbacks:
        callback.on_start(state)
    model.train()
    part = train if callable(train) else shard(train, world)
    cells_per_draw = rank_config(config, world).batch_size
    stopped = False
    resumed_at, started = state.elapsed_s, time.monotonic()
    while state.step < config.steps and not stopped:
        cells, weights = _draw(part, cells_per_draw, generator)
        step = Step(collate(cells), weights, anchor)
        loss = group.mean(_optimise(network, optimizer, step, config, always_backward=world.distributed))
        scheduler.step()
        state.step += 1
        for callback in callbacks:
            callback.on_step(state.step, config.steps, loss)
        stopped = group.any(any(callback.should_stop() for callback in callbacks))
        state.elapsed_s = resumed_at + time.monotonic() - started
        if state.step % config.eval_every == 0 or state.step == config.steps or stopped:
            _evaluate(state, validation, config, callbacks, train_loss=loss, group=group)
            stopped = stopped or group.any(_out_of_patience(state, config))
    if not state.best_state:
        state.best_state = copy.deepcopy(model.state_dict())
    for callback in callbacks:
        callback.on_end(state)
    return FitResult(state.best_state, state.best_metrics, state.history)


def _cosine(config: TrainConfig) -> Callable[[int], float]:
    floor = config.final_lr_fraction

    def factor(step: int) -> float:
        progress = min(step / max(config.steps, 1), 1.0)
        return floor + (1 - floor) * 0.5 * (1 + math.cos(math.pi * progress))

    return factor


def _out_of_patience(state: TrainingState, config: TrainConfig) -> bool:
    """``config.patience`` evaluations have passed since the best one."""
    if config.patience <= 0 or not state.best_metrics:
        return False
    since_best = sum(entry["step"] > state.best_metrics["step"] for entry in state.history)
    return since_best >= config.patience


def _draw(
    train: Sequence[Scenario] | Sampler, count: int, generator: torch.Generator
) -> tuple[list[Scenario], torch.Tensor | None]:
    """One step's cells and their loss weights (None: alike)."""
    if callable(train):
        drawn = train(generator)
        if isinstance(drawn, WeightedCells):
            return drawn.cells, torch.tensor(drawn.weights, dtype=torch.float64)
        return drawn, None
    if not train:
        raise ValueError("no training scenarios")
    picks = torch.randint(len(train), (min(count, len(train)),), generator=generator)
    return [train[int(i)] for i in picks], None


@dataclass(frozen=True)
class Step:
    """What one optimiser step trains on: the batch, its cells' loss weights (None: alike) and
    the weights to pull toward (None: no pull)."""

    batch: Batch
    weights: torch.Tensor | None
    anchor: list[torch.Tensor] | None


def _anchor_penalty(model: torch.nn.Module, anchor: list[torch.Tensor]) -> torch.Tensor:
    """Squared distance of the weights to ``anchor`` (L2-SP)."""
    return sum(((p - a) ** 2).sum() for p, a in zip(model.parameters(), anchor, strict=True))  # type: ignore[return-value]


def _optimise(
    model: LOGNN, optimizer: torch.optim.Optimizer, step: Step, config: TrainConfig, always_backward: bool = False
) -> float:
    """One optimiser step; the batch's loss, without the anchor's pull (NaN when not finite).

    ``always_backward`` (data parallelism): every rank must join the gradient all-reduce of
    every step, so a non-finite loss still goes backward; its non-finite gradients, averaged
    into every rank's, then make all ranks skip the step together.
    """
    optimizer.zero_grad(set_to_none=True)
    loss = training_loss(model, step.batch, config, step.weights)
    if not torch.isfinite(loss) and not always_backward:
        # A non-finite loss carries no usable direction; skip the step rather than poison Adam.
        return float("nan")
    objective = loss
    if step.anchor is not None:
        objective = loss + config.anchor_weight * _anchor_penalty(model, step.anchor)
    objective.backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip, error_if_nonfinite=False)
    if all(p.grad is None or torch.isfinite(p.grad).all() for p in model.parameters()):
        optimizer.step()
    return float(loss.detach()) if torch.isfinite(loss) else float("nan")


def _evaluate(
    state: TrainingState,
    validation: Sequence[Scenario],
    config: TrainConfig,
    callbacks: Sequence[Callback],
    train_loss: float,
    group: ProcessGroup,
) -> None:
    metrics = {"step": state.step, "train_loss": train_loss, "elapsed_s": round(state.elapsed_s, 1)}
    if group.world.distributed:
        state.rank_generators = group.gather(state.generator.get_state())
    if validation:
        metrics.update(_split_validation(state.model, validation, config, group))
        if not state.best_metrics or metrics["score"] < state.best_metrics.get("score", math.inf):
            state.best_metrics = dict(metrics)
            state.best_state = copy.deepcopy(state.model.state_dict())
    else:
        state.best_metrics = dict(metrics)
        state.best_state = copy.deepcopy(state.model.state_dict())
    state.history.append(metrics)
    for callback in callbacks:
        callback.on_evaluate(state.step, metrics)


def _split_validation(
    model: LOGNN, validation: Sequence[Scenario], config: TrainConfig, group: ProcessGroup
) -> dict[str, float]:
    """:func:`validation_metrics` on the whole set, each rank scoring its shard: the same
    figures on every rank (up to float rounding of the combined means)."""
    if not group.world.distributed:
        return validation_metrics(model, validation, config)
    mine = shard(validation, group.world)
    part = (validation_metrics(model, mine, config), len(mine)) if mine else ({}, 0)
    return combine_means(group.gather(part))


class TimeLimit(Callback):
    """Stops the run once ``seconds`` of wall time have passed."""

    def __init__(self, seconds: float) -> None:
        self.deadline = time.monotonic() + seconds

    def should_stop(self) -> bool:
        return time.monotonic() >= self.deadline
