"""One unsupervised trainer for pretraining and fine-tuning, and the ``lognn train`` command.

The loss is the delay objective itself (SPEC section 2), through
:func:`service.problem.relaxed_user_delays`: float32 network, float64 objective, KKT CPU
split, per-scenario normalisation by the computing lower bound. docs/MODEL.md explains
the numerics. :func:`fit` is one loop with callbacks for progress, evaluation and
checkpointing; the service's fine-tune jobs call it too.
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Callable, Sequence

import torch

from service.allocator import DEFAULT_PIPELINE, allocate, link_power, link_scores, soft_offload
from service.data import PaperDistribution, held_out_set
from service.model import LOGNN, LOGNNConfig, masked_softmax
from service.problem import (Allocation, Batch, Scenario, collate, computing_lower_bound, evaluate,
                             link_delays, normalise, relaxed_user_delays)

# Paper: 2048 training samples per epoch.
SAMPLES_PER_EPOCH = 2048


@dataclass
class TrainConfig:
    """Every knob of one training run; ``lognn train --config FILE`` reads these names."""

    steps: int = 200
    learning_rate: float = 1e-4
    batch_size: int = 32
    seed: int = 0
    eval_every: int = 50
    final_lr_fraction: float = 0.1
    grad_clip: float = 1.0
    cpu_head_weight: float = 0.2
    rate_floor: float = 1e-9
    sqrt_eps: float = 1e-12
    eval_pipeline: str = DEFAULT_PIPELINE
    threads: int = 1
    min_servers: int = 2
    max_servers: int = 35
    min_ratio: float = 2.0
    max_ratio: float = 4.0
    real_units_fraction: float = 0.1
    sparse_fraction: float = 0.1
    held_out: int = 48
    equal_links: bool = True
    model: dict = field(default_factory=dict)

    def distribution(self) -> PaperDistribution:
        return PaperDistribution(self.min_servers, self.max_servers, self.min_ratio, self.max_ratio,
                                 group_size=self.batch_size, real_units_fraction=self.real_units_fraction,
                                 sparse_fraction=self.sparse_fraction, equal_links=self.equal_links)

    @classmethod
    def from_dict(cls, values: dict) -> "TrainConfig":
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"unknown training config fields: {', '.join(unknown)}")
        return cls(**values)


class Callback:
    """Hooks of :func:`fit`; every method is a no-op unless overridden."""

    def on_start(self, state: "TrainingState") -> None:
        """Called once before the first step, with the live training state."""

    def on_step(self, step: int, total: int, loss: float) -> None:
        """After optimiser step ``step`` (1-based) of ``total``."""

    def on_evaluate(self, step: int, metrics: dict[str, float]) -> None:
        """After each evaluation on the validation set."""

    def should_stop(self) -> bool:
        return False

    def on_end(self, state: "TrainingState") -> None:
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

    def to_checkpoint(self, config: TrainConfig) -> dict:
        return {"config": self.model.config.to_dict(), "train_config": asdict(config),
                "state_dict": self.model.state_dict(), "optimizer": self.optimizer.state_dict(),
                "scheduler": self.scheduler.state_dict(), "generator": self.generator.get_state(),
                "step": self.step, "elapsed_s": self.elapsed_s, "best_metrics": self.best_metrics,
                "best_state": self.best_state,
                "history": self.history}

    def restore(self, checkpoint: dict) -> None:
        self.model.load_state_dict(checkpoint["state_dict"])
        self.optimizer.load_state_dict(checkpoint["optimizer"])
        self.scheduler.load_state_dict(checkpoint["scheduler"])
        self.generator.set_state(checkpoint["generator"])
        self.step = int(checkpoint["step"])
        self.elapsed_s = float(checkpoint.get("elapsed_s", 0.0))
        self.best_metrics = dict(checkpoint["best_metrics"])
        self.best_state = dict(checkpoint["best_state"])
        self.history = list(checkpoint["history"])


@dataclass
class FitResult:
    best_state: dict
    best_metrics: dict
    history: list[dict]


def training_loss(model: LOGNN, batch: Batch, config: TrainConfig) -> torch.Tensor:
    """Scalar loss of a raw-unit batch: mean over scenarios of log(relaxed delay / lower bound).

    The network runs in float32; its scores are cast to float64 before the objective, so a
    rate near 0 gives a large but finite delay instead of an overflow. Dividing by the
    computing lower bound puts every size and unit system on one scale, and the log keeps
    one bad scenario from dominating a batch. A second, small term trains the CPU head on
    the detached offload so the paper's softmax pipeline stays meaningful.
    """
    canonical, _ = normalise(batch)
    scores = link_scores(model, canonical)
    offload = soft_offload(canonical, scores)
    power = link_power(canonical, scores)
    delays = relaxed_user_delays(canonical, offload, power, config.rate_floor, config.sqrt_eps)
    bound = computing_lower_bound(canonical)
    loss = torch.log(delays.mean() / bound).mean()
    if config.cpu_head_weight > 0:
        loss = loss + config.cpu_head_weight * _cpu_head_loss(canonical, scores, offload.detach(), bound, config)
    return loss


def _cpu_head_loss(canonical: Batch, scores, offload: torch.Tensor, bound: torch.Tensor,
                   config: TrainConfig) -> torch.Tensor:
    cpu = masked_softmax(scores.cpu.double(), canonical.link_mask, dim=-2) * canonical.cpu.unsqueeze(-2)
    ones = torch.ones_like(offload)
    _, computing = link_delays(canonical, Allocation(offload, ones, cpu), cpu_floor=config.rate_floor)
    per_user = computing.sum(-1).masked_fill(~canonical.user_mask, 0.0).sum(-1)
    return torch.log(per_user / canonical.user_mask.sum(-1) / bound).mean()


def mean_delay(model: LOGNN, scenarios: Sequence[Scenario], pipeline: str = DEFAULT_PIPELINE) -> float:
    """Exact float64 mean per-user delay of the model's feasible allocations, averaged over scenarios."""
    if not scenarios:
        raise ValueError("mean_delay needs at least one scenario")
    was_training = model.training
    model.eval()
    try:
        total = 0.0
        for scenario in scenarios:
            batch = scenario.as_batch()
            allocation = allocate(model, batch, pipeline).scenario(batch, 0)
            total += evaluate(scenario, allocation).mean
    finally:
        model.train(was_training)
    return total / len(scenarios)


def validation_metrics(model: LOGNN, scenarios: Sequence[Scenario], config: TrainConfig) -> dict[str, float]:
    """Held-out relaxed loss and exact mean delay (the model is switched to eval and back)."""
    was_training = model.training
    model.eval()
    try:
        with torch.no_grad():
            losses = [float(training_loss(model, collate([s]), config)) for s in scenarios]
        delay = mean_delay(model, scenarios, config.eval_pipeline)
    finally:
        model.train(was_training)
    return {"loss": sum(losses) / len(losses), "mean_delay": delay}


def fit(model: LOGNN, train: Sequence[Scenario] | Callable[[torch.Generator], list[Scenario]],
        config: TrainConfig, validation: Sequence[Scenario] = (),
        callbacks: Sequence[Callback] = (), resume: dict | None = None) -> FitResult:
    """Train ``model`` in place by minimising the delay objective; keep the best validation model.

    ``train`` is a fixed list of scenarios (batches of ``batch_size`` are sampled from it)
    or a sampler called with the run's generator, each call returning one batch.
    Without validation scenarios the last model counts as the best. ``resume`` is a
    checkpoint written by :class:`Checkpointing`.
    """
    torch.manual_seed(config.seed)
    generator = torch.Generator().manual_seed(config.seed)
    optimizer = torch.optim.Adam(model.parameters(), lr=config.learning_rate)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, _cosine(config))
    state = TrainingState(model, optimizer, scheduler, generator)
    if resume is not None:
        state.restore(resume)
    for callback in callbacks:
        callback.on_start(state)
    model.train()
    stopped = False
    resumed_at, started = state.elapsed_s, time.monotonic()
    while state.step < config.steps and not stopped:
        batch = collate(_draw(train, config.batch_size, generator))
        loss = _optimise(model, optimizer, batch, config)
        scheduler.step()
        state.step += 1
        for callback in callbacks:
            callback.on_step(state.step, config.steps, loss)
        stopped = any(callback.should_stop() for callback in callbacks)
        state.elapsed_s = resumed_at + time.monotonic() - started
        if state.step % config.eval_every == 0 or state.step == config.steps or stopped:
            _evaluate(state, validation, config, callbacks, train_loss=loss)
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


def _draw(train, count: int, generator: torch.Generator) -> list[Scenario]:
    if callable(train):
        return train(generator)
    if not train:
        raise ValueError("no training scenarios")
    picks = torch.randint(len(train), (min(count, len(train)),), generator=generator)
    return [train[int(i)] for i in picks]


def _optimise(model: LOGNN, optimizer: torch.optim.Optimizer, batch: Batch, config: TrainConfig) -> float:
    optimizer.zero_grad(set_to_none=True)
    loss = training_loss(model, batch, config)
    if not torch.isfinite(loss):
        # A non-finite loss carries no usable direction; skip the step rather than poison Adam.
        return float("nan")
    loss.backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip, error_if_nonfinite=False)
    if all(p.grad is None or torch.isfinite(p.grad).all() for p in model.parameters()):
        optimizer.step()
    return float(loss.detach())


def _evaluate(state: TrainingState, validation: Sequence[Scenario], config: TrainConfig,
              callbacks: Sequence[Callback], train_loss: float) -> None:
    metrics = {"step": state.step, "train_loss": train_loss, "elapsed_s": round(state.elapsed_s, 1)}
    if validation:
        metrics.update(validation_metrics(state.model, validation, config))
        if not state.best_metrics or metrics["mean_delay"] < state.best_metrics["mean_delay"]:
            state.best_metrics = dict(metrics)
            state.best_state = copy.deepcopy(state.model.state_dict())
    else:
        state.best_metrics = dict(metrics)
        state.best_state = copy.deepcopy(state.model.state_dict())
    state.history.append(metrics)
    for callback in callbacks:
        callback.on_evaluate(state.step, metrics)


class ProgressBar(Callback):
    """A tqdm bar with the running loss; tqdm shows the ETA."""

    def __init__(self, description: str = "train") -> None:
        self.description = description
        self.bar = None

    def on_step(self, step: int, total: int, loss: float) -> None:
        if self.bar is None:
            from tqdm import tqdm
            self.bar = tqdm(total=total, initial=step - 1, desc=self.description, unit="step")
        self.bar.update(1)
        self.bar.set_postfix(loss=f"{loss:.4f}")

    def on_evaluate(self, step: int, metrics: dict[str, float]) -> None:
        if self.bar is not None and "mean_delay" in metrics:
            self.bar.write(f"step {step}: held-out loss {metrics['loss']:.4f}, mean delay {metrics['mean_delay']:.4f}")

    def on_end(self, state: TrainingState) -> None:
        if self.bar is not None:
            self.bar.close()


class Checkpointing(Callback):
    """After every evaluation, saves the full training state to ``directory/checkpoint.pt``
    (resumable) and the best model to ``directory/best.pt``; both load with weights_only=True."""

    def __init__(self, directory: Path, config: TrainConfig) -> None:
        self.directory = Path(directory)
        self.config = config
        self.state: TrainingState | None = None

    def on_start(self, state: TrainingState) -> None:
        self.state = state
        self.directory.mkdir(parents=True, exist_ok=True)

    def on_evaluate(self, step: int, metrics: dict[str, float]) -> None:
        assert self.state is not None
        _save_atomically(self.state.to_checkpoint(self.config), self.directory / "checkpoint.pt")
        best = {"config": self.state.model.config.to_dict(), "state_dict": self.state.best_state,
                "metrics": self.state.best_metrics}
        _save_atomically(best, self.directory / "best.pt")
        (self.directory / "history.json").write_text(json.dumps(self.state.history, indent=1))


class TimeLimit(Callback):
    """Stops the run once ``seconds`` of wall time have passed."""

    def __init__(self, seconds: float) -> None:
        self.deadline = time.monotonic() + seconds

    def should_stop(self) -> bool:
        return time.monotonic() >= self.deadline


def _save_atomically(payload: dict, path: Path) -> None:
    temporary = path.with_suffix(".tmp")
    torch.save(payload, temporary)
    temporary.replace(path)


def load_checkpoint(path: Path) -> dict:
    return torch.load(path, map_location="cpu", weights_only=True)


# -- the ``lognn train`` command --------------------------------------------------------------

QUICK = {"steps": 30, "batch_size": 8, "eval_every": 15, "max_servers": 6, "held_out": 8,
         "learning_rate": 1e-3}


def register(subparsers) -> None:
    parser = subparsers.add_parser("train", help="train a LOGNN by unsupervised delay minimisation")
    parser.add_argument("--config", type=Path, help="JSON file of TrainConfig fields (flags override it)")
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--steps", type=int, help="optimiser steps")
    group.add_argument("--epochs", type=float, help=f"epochs of {SAMPLES_PER_EPOCH} samples (the paper's unit)")
    parser.add_argument("--lr", type=float, dest="learning_rate")
    parser.add_argument("--batch-size", type=int)
    parser.add_argument("--seed", type=int)
    parser.add_argument("--eval-every", type=int)
    parser.add_argument("--threads", type=int)
    parser.add_argument("--quick", action="store_true", help="a tiny run that finishes in seconds (smoke tests)")
    parser.add_argument("--time-limit", type=float, help="stop after this many seconds of wall time")
    parser.add_argument("--out", type=Path, default=Path("runs/train"), help="run directory (checkpoints, history)")
    parser.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.pt")
    parser.add_argument("--init", type=Path, help="start from this checkpoint's weights (fine-tuning)")
    parser.add_argument("--publish", type=Path, metavar="STORE_DIR",
                        help="publish the best model into this model store")
    parser.add_argument("--bench-quick", action="store_true",
                        help="with --publish: add the quick quality benchmark's summary to the manifest metrics")
    parser.set_defaults(handler=run_train)


def config_from_args(args: argparse.Namespace, base: dict | None = None) -> TrainConfig:
    """The run's config: ``base`` (a resumed run's own), then --config, --quick, then flags.

    Fields of ``base`` that this version no longer knows are dropped, so a checkpoint of an
    older trainer still resumes; a --config file must name known fields only.
    """
    known = {f.name for f in fields(TrainConfig)}
    values: dict = {name: value for name, value in (base or {}).items() if name in known}
    if args.config is not None:
        values.update(json.loads(args.config.read_text()))
    if args.quick:
        values.update(QUICK)
    for name in ("steps", "learning_rate", "batch_size", "seed", "eval_every", "threads"):
        if getattr(args, name) is not None:
            values[name] = getattr(args, name)
    config = TrainConfig.from_dict(values)
    if args.epochs is not None:
        config.steps = max(1, round(args.epochs * SAMPLES_PER_EPOCH / config.batch_size))
    return config


def run_train(args: argparse.Namespace) -> int:
    resume = load_checkpoint(args.out / "checkpoint.pt") if args.resume else None
    config = config_from_args(args, resume["train_config"] if resume else None)
    torch.set_num_threads(config.threads)
    model = LOGNN(LOGNNConfig.from_dict(config.model))
    if args.init is not None:
        model.load_state_dict(load_checkpoint(args.init)["state_dict"])
    validation = held_out_set(config.held_out, distribution=config.distribution())
    callbacks: list[Callback] = [ProgressBar(), Checkpointing(args.out, config)]
    if args.time_limit is not None:
        callbacks.append(TimeLimit(args.time_limit))
    started = time.monotonic()
    result = fit(model, config.distribution(), config, validation, callbacks, resume=resume)
    wall = time.monotonic() - started
    print(json.dumps({"best": result.best_metrics, "wall_s": round(wall, 1), "out": str(args.out)}))
    if args.publish is not None:
        model.load_state_dict(result.best_state)
        version = publish(model, args.publish, config, result, validation, args.bench_quick)
        print(f"published version {version} into {args.publish}")
    return 0


def publish(model: LOGNN, store_dir: Path, config: TrainConfig, result: FitResult,
            validation: Sequence[Scenario], bench_quick: bool) -> str:
    """Publish ``model`` (the best one of ``result``) as a new active version of the store."""
    from model_store.store import ModelStore

    last = result.history[-1] if result.history else {}
    metrics = {"held_out_mean_delay": mean_delay(model, validation, DEFAULT_PIPELINE),
               "held_out_pipeline": DEFAULT_PIPELINE, "held_out_scenarios": len(validation),
               "held_out_loss": result.best_metrics.get("loss"), "best_step": result.best_metrics.get("step"),
               "selection_pipeline": config.eval_pipeline}
    if bench_quick:
        from service.bench.quality import quality_summary
        metrics["bench_quality_quick"] = quality_summary(model, quick=True)
    training_data = {"distribution": "paper U(0,1)", "servers": [config.min_servers, config.max_servers],
                     "users_per_server": [config.min_ratio, config.max_ratio],
                     "real_units_fraction": config.real_units_fraction,
                     "sparse_fraction": config.sparse_fraction, "steps_run": last.get("step", 0),
                     "wall_s": last.get("elapsed_s"), "seed": config.seed, "train_config": asdict(config)}
    return ModelStore(store_dir).publish(model, parent=None, training_data=training_data, metrics=metrics,
                                         activate=True)
