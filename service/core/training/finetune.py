"""The fine-tune recipe: how recent scenarios become a candidate model and a publish decision.

A fine-tune trains a copy of a base model on scenarios it was asked to adapt to, holds some
of them out, and compares candidate and base on those with the exact objective. The service's
fine-tune jobs run this recipe in a child process and publish when it accepts.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch

from service.core.evaluation import model_mean_delay
from service.core.model import LOGNN
from service.core.postprocess import DEFAULT_PIPELINE
from service.core.problem import Scenario

from .config import TrainConfig
from .loop import Callback, fit


def split_held_out(scenarios: Sequence[Scenario], fraction: float, seed: int) -> tuple[list[Scenario], list[Scenario]]:
    """A seeded shuffle into (train, held out), with at least one scenario in each."""
    order = torch.randperm(len(scenarios), generator=torch.Generator().manual_seed(seed)).tolist()
    held = min(max(1, round(fraction * len(scenarios))), len(scenarios) - 1)
    return [scenarios[i] for i in order[held:]], [scenarios[i] for i in order[:held]]


def fine_tune_config(*, steps: int, learning_rate: float, seed: int, threads: int, train_count: int) -> TrainConfig:
    """The training config of a fine-tune of ``steps`` steps on ``train_count`` scenarios."""
    return TrainConfig(
        steps=steps,
        learning_rate=learning_rate,
        batch_size=min(32, train_count),
        seed=seed,
        eval_every=max(1, steps // 5),
        threads=threads,
        eval_pipeline=DEFAULT_PIPELINE,
    )


@dataclass(frozen=True)
class FineTuneOutcome:
    """The trained candidate, both models' held-out mean delays and the publish decision.

    ``accepted`` is True when the candidate may be published; ``reason`` says why not.
    """

    candidate: LOGNN
    validation: dict[str, float]
    best_step: int | None
    accepted: bool
    reason: str | None


def fine_tune(
    base: LOGNN,
    train: Sequence[Scenario],
    held_out: Sequence[Scenario],
    config: TrainConfig,
    callbacks: Sequence[Callback] = (),
) -> FineTuneOutcome:
    """Train a copy of ``base`` on ``train`` and decide on ``held_out``: accepted when the
    candidate's mean delay is finite and no worse than the base's."""
    candidate = copy.deepcopy(base)
    result = fit(candidate, train, config, validation=held_out, callbacks=callbacks)
    candidate.load_state_dict(result.best_state)
    validation = {
        "active": model_mean_delay(base, held_out, DEFAULT_PIPELINE),
        "candidate": model_mean_delay(candidate, held_out, DEFAULT_PIPELINE),
    }
    best_step = result.best_metrics.get("step")
    if not math.isfinite(validation["candidate"]):
        reason = f"the candidate's held-out mean delay is {validation['candidate']} (training diverged)"
        return FineTuneOutcome(candidate, validation, best_step, False, reason)
    if not validation["candidate"] <= validation["active"]:
        return FineTuneOutcome(candidate, validation, best_step, False, None)
    return FineTuneOutcome(candidate, validation, best_step, True, None)
