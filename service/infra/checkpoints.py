"""Training checkpoints as a training callback: the full state, resumable, and the best model."""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

from model_store.files import atomic_write
from service.core.training import Callback, TrainConfig, TrainingState

from .storage import save_checkpoint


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
        if self.state is None:
            raise RuntimeError("Checkpointing.on_evaluate called before on_start")
        save_checkpoint(self.state.to_checkpoint(self.config), self.directory / "checkpoint.pt")
        best = {
            "config": self.state.model.config.to_dict(),
            "state_dict": self.state.best_state,
            "metrics": self.state.best_metrics,
            "train_config": asdict(self.config),
        }
        save_checkpoint(best, self.directory / "best.pt")
        atomic_write(self.directory / "history.json", json.dumps(self.state.history, indent=1).encode())
