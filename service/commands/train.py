"""``lognn train``: pretrain (or fine-tune from a checkpoint) a LOGNN and optionally publish it."""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, fields
from pathlib import Path
from typing import Any

import torch

from service.core.model import LOGNN, LOGNNConfig
from service.core.problem import Scenario
from service.core.training import SAMPLES_PER_EPOCH, Callback, FitResult, TimeLimit, TrainConfig, TrainingState, fit
from service.core.training.config import DATA_PARALLEL_BATCHES
from service.core.training.distributed import (
    ProcessGroup,
    World,
    close_process_group,
    init_process_group,
    rank_config,
    threads_per_process,
)
from service.infra.storage import Checkpointing, load_checkpoint, model_from_checkpoint, open_store, publish_model

# A run of seconds for smoke tests: small groups of three small families, one held-out cell each.
# What --publish can publish: the best held-out evaluation's weights or the last step's.
PUBLISHED_WEIGHTS = ("best", "final")
QUICK = {
    "steps": 30,
    "batch_size": 8,
    "eval_every": 15,
    "held_out": 1,
    "target_links": 500,
    "learning_rate": 1e-3,
    "families": {"paper": 1.0, "pathloss": 1.0, "hotspots": 1.0},
}


# Seconds between the bar's updates when stderr is a file or a pipe (a job's log), where each
# update is one more line rather than a redraw.
LOGGED_UPDATE_S = 30.0


class ProgressBar(Callback):
    """A tqdm bar with the running loss; tqdm shows the ETA. Into a log (stderr not a terminal)
    it writes a line every :data:`LOGGED_UPDATE_S` seconds instead of updating in place."""

    def __init__(self, description: str = "train") -> None:
        self.description = description
        self.bar: Any = None

    def on_step(self, step: int, total: int, loss: float) -> None:
        if self.bar is None:
            from tqdm import tqdm

            logged = not sys.stderr.isatty()
            self.bar = tqdm(
                total=total,
                initial=step - 1,
                desc=self.description,
                unit="step",
                mininterval=LOGGED_UPDATE_S if logged else 0.1,
                ascii=logged,
            )
        # The postfix first and without its own refresh (tqdm's default redraws on every call,
        # so every step reached the log); update draws both at the bar's interval.
        self.bar.set_postfix(loss=f"{loss:.4f}", refresh=False)
        self.bar.update(1)

    def on_evaluate(self, step: int, metrics: dict[str, float]) -> None:
        if self.bar is not None and "mean_delay" in metrics:
            self.bar.write(f"step {step}: held-out loss {metrics['loss']:.4f}, mean delay {metrics['mean_delay']:.4f}")

    def on_end(self, state: TrainingState) -> None:
        if self.bar is not None:
            self.bar.close()


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("train", help="train a LOGNN by unsupervised delay minimisation")
    parser.add_argument("--config", type=Path, help="JSON file of TrainConfig fields (flags override it)")
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--steps", type=int, help="optimiser steps")
    group.add_argument("--epochs", type=float, help=f"epochs of {SAMPLES_PER_EPOCH} samples (the paper's unit)")
    parser.add_argument("--lr", type=float, dest="learning_rate", help="Adam's learning rate (default: the config's)")
    parser.add_argument("--batch-size", type=int, help="cells per optimiser step (default: the config's)")
    parser.add_argument("--seed", type=int, help="seed of the data and the initial weights (default: the config's)")
    parser.add_argument("--eval-every", type=int, help="steps between held-out evaluations (default: the config's)")
    parser.add_argument(
        "--threads", type=int, help="torch threads (default: the config's; under torchrun, cores / processes)"
    )
    parser.add_argument(
        "--data-parallel-batch",
        choices=DATA_PARALLEL_BATCHES,
        help="under torchrun: split each step's batch between the processes, or draw a whole batch per "
        "process (default: the config's, split)",
    )
    parser.add_argument("--quick", action="store_true", help="a tiny run that finishes in seconds (smoke tests)")
    parser.add_argument("--time-limit", type=float, help="stop after this many seconds of wall time")
    parser.add_argument("--out", type=Path, default=Path("runs/train"), help="run directory (checkpoints, history)")
    parser.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.pt")
    parser.add_argument(
        "--init", type=Path, help="start from this checkpoint's model, architecture included (fine-tuning)"
    )
    parser.add_argument(
        "--publish", type=Path, metavar="STORE_DIR", help="publish the run's model into this model store"
    )
    parser.add_argument(
        "--publish-weights",
        choices=PUBLISHED_WEIGHTS,
        default="best",
        help="what --publish publishes: the best held-out evaluation's weights, or the last step's "
        "(for a long run whose held-out scores differ by less than their noise)",
    )
    parser.set_defaults(handler=run_train)


def config_from_args(args: argparse.Namespace, base: dict | None = None, world: World = World()) -> TrainConfig:
    """The run's config: ``base`` (a resumed run's own), then --config, --quick, then flags.

    Fields of ``base`` that this version no longer knows are dropped, so a checkpoint of an
    older trainer still resumes; a --config file must name known fields only. --epochs counts
    the samples of all ``world``'s ranks per step.
    """
    known = {f.name for f in fields(TrainConfig)}
    values: dict = {name: value for name, value in (base or {}).items() if name in known}
    if args.config is not None:
        values.update(json.loads(args.config.read_text()))
    if args.quick:
        values.update(QUICK)
    for name in ("steps", "learning_rate", "batch_size", "seed", "eval_every", "threads", "data_parallel_batch"):
        if getattr(args, name) is not None:
            values[name] = getattr(args, name)
    config = TrainConfig.from_dict(values)
    if args.epochs is not None:
        ranks_drawing = world.size if config.data_parallel_batch == "per-rank" else 1
        config.steps = max(1, round(args.epochs * SAMPLES_PER_EPOCH / (config.batch_size * ranks_drawing)))
    return config


def initial_model(args: argparse.Namespace, config: TrainConfig) -> LOGNN:
    """The model to train: ``--init``'s checkpoint rebuilt from its own config, or a fresh one."""
    if args.init is not None:
        return model_from_checkpoint(args.init)
    return LOGNN(LOGNNConfig.from_dict(config.model))


def run_train(args: argparse.Namespace) -> int:
    """Train in this process, or as one rank of a ``torchrun`` world (docs/OPERATIONS.md,
    "Training under torchrun"): the world comes from torchrun's environment."""
    world = World.from_env(os.environ)
    # The trainer runs on the CPU, so the ranks talk over gloo (nccl is for CUDA models).
    group = init_process_group(world, torch.device("cpu"))
    try:
        return train_in(group, args)
    finally:
        group.barrier()
        close_process_group()


def train_in(group: ProcessGroup, args: argparse.Namespace) -> int:
    """One rank's run: all ranks train alike; rank 0 alone shows progress, writes the run
    directory, prints the result and publishes."""
    world = group.world
    resume = load_checkpoint(args.out / "checkpoint.pt") if args.resume else None
    # Every rank has read the checkpoint before rank 0 can overwrite it at its first evaluation.
    group.barrier()
    config = config_from_args(args, resume["train_config"] if resume else None, world)
    torch.set_num_threads(torch_threads(args, config, world))
    # --seed is the seed of the initial weights too: the same on every rank and every run.
    torch.manual_seed(config.seed)
    model = initial_model(args, config)
    validation = config.validation_set()
    callbacks = rank_callbacks(args, config, world)
    started = time.monotonic()
    sampler = rank_config(config, world).mixture()
    result = fit(model, sampler, config, validation, callbacks, resume=resume, group=group)
    wall = time.monotonic() - started
    if not world.is_main:
        return 0
    summary = {"best": result.best_metrics, "wall_s": round(wall, 1), "out": str(args.out), "processes": world.size}
    print(json.dumps(summary))
    if args.publish is not None:
        if args.publish_weights == "best":
            model.load_state_dict(result.best_state)
        version = publish(model, args.publish, config, result, validation, args)
        print(f"published version {version} into {args.publish}")
    return 0


def rank_callbacks(args: argparse.Namespace, config: TrainConfig, world: World) -> list[Callback]:
    """The progress bar and the run directory's checkpoints on rank 0 alone (one writer of
    OUT); the time limit on every rank (:func:`fit` makes the ranks agree on stopping)."""
    callbacks: list[Callback] = [ProgressBar(), Checkpointing(args.out, config)] if world.is_main else []
    if args.time_limit is not None:
        callbacks.append(TimeLimit(args.time_limit))
    return callbacks


def torch_threads(args: argparse.Namespace, config: TrainConfig, world: World) -> int:
    """--threads when given; else the config's alone, or this machine's cores / K for each of
    K > 1 torchrun processes."""
    if args.threads is not None or not world.distributed:
        return config.threads
    return threads_per_process(len(os.sched_getaffinity(0)), world)


def publish(
    model: LOGNN,
    store_dir: Path,
    config: TrainConfig,
    result: FitResult,
    validation: Sequence[Scenario],
    args: argparse.Namespace,
) -> str:
    """Publish ``model`` (``result``'s best or last weights, as --publish-weights chose) as a
    new active version of the store, its manifest naming the command line that made it."""
    last = result.history[-1] if result.history else {}
    chosen = result.best_metrics if args.publish_weights == "best" else last
    metrics: dict = {
        "held_out_loss": chosen.get("loss"),
        "published_step": chosen.get("step"),
        "published_weights": args.publish_weights,
        "selection_pipeline": config.eval_pipeline,
    }
    training_data = {
        "command": shlex.join(["lognn", *sys.argv[1:]]),
        "distribution": "scenario family mixture",
        "families": config.families,
        "initial_weights": str(args.init) if args.init is not None else None,
        "target_links": config.target_links,
        "steps_run": last.get("step", 0),
        "wall_s": last.get("elapsed_s"),
        "seed": config.seed,
        "train_config": asdict(config),
    }
    return publish_model(
        open_store(store_dir),
        model,
        parent=None,
        held_out=validation,
        training_data=training_data,
        metrics=metrics,
        activate=True,
    )
