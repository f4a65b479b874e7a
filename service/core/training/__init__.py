"""Unsupervised training of the LOGNN: the config, the losses, the loop and the fine-tune recipe."""

from .config import SAMPLES_PER_EPOCH, TrainConfig
from .finetune import (
    DEFAULT_RECIPE,
    FineTuneOutcome,
    FineTuneRecipe,
    GateReport,
    PublishGate,
    fine_tune,
    fine_tune_config,
    held_out_count,
    judge,
    scenarios_needed,
    split_held_out,
    trained_families,
)
from .loop import Callback, FitResult, TimeLimit, TrainingState, WeightedCells, fit, validation_metrics
from .loss import log_ratio_to_bound, soft_allocation_loss, training_loss

__all__ = [
    "DEFAULT_RECIPE",
    "SAMPLES_PER_EPOCH",
    "Callback",
    "FineTuneOutcome",
    "FineTuneRecipe",
    "FitResult",
    "GateReport",
    "PublishGate",
    "TimeLimit",
    "TrainConfig",
    "TrainingState",
    "WeightedCells",
    "fine_tune",
    "fine_tune_config",
    "fit",
    "held_out_count",
    "judge",
    "log_ratio_to_bound",
    "scenarios_needed",
    "soft_allocation_loss",
    "split_held_out",
    "trained_families",
    "training_loss",
    "validation_metrics",
]
