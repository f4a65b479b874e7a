"""The one training configuration: every knob of a pretraining or fine-tuning run."""

from __future__ import annotations

from dataclasses import dataclass, field, fields

from service.core.data import DEFAULT_WEIGHTS, FAMILIES, Mixture, reference_set
from service.core.postprocess import DEFAULT_PIPELINE
from service.core.problem import Scenario

# Seed of the validation cells: fixed so every run, checkpoint and benchmark sees the same ones,
# and different from the reference sets' seed, so benchmarks do not score on training's choice.
HELD_OUT_SEED = 20240918

# How a data-parallel run draws its batches (TrainConfig.data_parallel_batch).
DATA_PARALLEL_BATCHES = ("split", "per-rank")

# Paper: 2048 training samples per epoch.
SAMPLES_PER_EPOCH = 2048


@dataclass
class TrainConfig:
    """Every knob of one training run; ``lognn train --config FILE`` reads these names.

    Pretraining draws its batches from the scenario families' :class:`Mixture`: each step is
    one group of cells of one family and one size, about ``target_links`` links in all
    (between 2 and ``batch_size`` cells). ``families`` weights the families; ``held_out``
    cells of every family with a positive weight form the validation set.

    A fine-tune's guards against forgetting (:mod:`.finetune`): ``replay_ratio`` > 0 adds a
    group of the mixture to every batch of its traffic, with that share of the step's loss
    (:class:`service.core.training.finetune.ReplaySampler`); ``anchor_weight`` > 0 adds
    ``anchor_weight`` times the squared distance of the weights to those training started
    from (L2-SP); ``patience`` > 0 stops after that many evaluations without a better
    validation score (the best model is kept either way).
    ``data_parallel_batch`` matters only under torchrun (docs/OPERATIONS.md).
    """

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
    families: dict[str, float] = field(default_factory=lambda: dict(DEFAULT_WEIGHTS))
    target_links: int = 10_000
    held_out: int = 4
    replay_ratio: float = 0.0
    anchor_weight: float = 0.0
    patience: int = 0
    model: dict = field(default_factory=dict)
    # Under K data-parallel processes (:mod:`.distributed`): "split" keeps each step's global
    # batch and divides it between the ranks; "per-rank" has every rank draw a whole batch, so
    # a step sees K times the cells (and K times fewer steps see the same cells).
    data_parallel_batch: str = "split"

    def __post_init__(self) -> None:
        if self.data_parallel_batch not in DATA_PARALLEL_BATCHES:
            raise ValueError(f"data_parallel_batch must be one of {DATA_PARALLEL_BATCHES}")
        if not 0 <= self.replay_ratio < 1 or self.anchor_weight < 0 or self.patience < 0:
            raise ValueError("need 0 <= replay_ratio < 1, anchor_weight >= 0 and patience >= 0")
        unknown = sorted(set(self.families) - set(FAMILIES))
        if unknown:
            raise ValueError(f"unknown families {unknown}; known: {sorted(FAMILIES)}")

    def mixture(self) -> Mixture:
        return Mixture(
            weights=self.families,
            target_links=self.target_links,
            min_cells=min(2, self.batch_size),
            max_cells=self.batch_size,
        )

    def validation_set(self) -> list[Scenario]:
        """``held_out`` fixed cells of every family in the mix (the same on every run)."""
        return [
            cell
            for name, weight in self.families.items()
            if weight > 0
            for cell in reference_set(name, self.held_out, seed=HELD_OUT_SEED)
        ]

    @classmethod
    def from_dict(cls, values: dict) -> TrainConfig:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"unknown training config fields: {', '.join(unknown)}")
        return cls(**values)
