"""Unsupervised training of the LOGNN: the config, the losses, the loop and the fine-tune recipe."""

from .config import SAMPLES_PER_EPOCH, TrainConfig
from .finetune import (
    FineTuneOutcome,
    GateReport,
    PublishGate,
    fine_tune,
    fine_tune_config,
    judge,
    split_held_out,
    trained_families,
)
from .loop import Callback, FitResult, TimeLimit, TrainingState, fit, validation_metrics
from .loss import log_ratio_to_bound, soft_allocation_loss, training_loss

__all__ = [
    "SAMPLES_PER_EPOCH",
    "Callback",
    "FineTuneOutcome",
    "FitResult",
    "GateReport",
    "PublishGate",
    "TimeLimit",
    "TrainConfig",
    "TrainingState",
    "fine_tune",
    "fine_tune_config",
    "fit",
    "judge",
    "log_ratio_to_bound",
    "soft_allocation_loss",
    "split_held_out",
    "trained_families",
    "training_loss",
    "validation_metrics",
]
