"""The fine-tune recipe, as plain numbers: the request schema (:mod:`service.api.schemas`) takes
the defaults of ``POST /finetune`` from here without importing torch."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class FineTuneRecipe:
    """A fine-tune's knobs, and in their defaults the ones that work: the defaults of ``POST
    /finetune`` (docs/BENCHMARKS.md, "Adaptation", measures them). Each step trains on a batch
    of traffic plus a group of the base's own training mixture with ``replay_ratio`` of the
    loss; ``anchor_weight`` pulls the weights toward the base's (L2-SP); the held-out traffic
    is scored ``evaluations`` times and training stops after ``patience`` scores without a
    better one, keeping the best."""

    steps: int = 300
    learning_rate: float = 1e-3
    replay_ratio: float = 0.5
    anchor_weight: float = 0.1
    evaluations: int = 10
    patience: int = 4


DEFAULT_RECIPE = FineTuneRecipe()
