"""The shell's files of models: the model store opened for LOGNN, one publish, training checkpoints.

The core never touches files; everything that writes or reads a model file goes through here
(or through :mod:`model_store`, which knows nothing of the model's class).
"""

from __future__ import annotations

import io
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from model_store import ModelStore
from model_store.files import atomic_write
from service.core.data import FAMILIES
from service.core.data import reference_set as data_reference_set
from service.core.evaluation import model_mean_delay
from service.core.model import LOGNN
from service.core.postprocess import DEFAULT_PIPELINE
from service.core.problem import Scenario
from service.core.problem.arrays import scenario_arrays, scenario_from_arrays


def open_store(root: Path) -> ModelStore:
    """The model store at ``root``, rebuilding LOGNNs from their checkpoints."""
    return ModelStore(root, build=LOGNN.from_checkpoint)


def publish_model(
    store: ModelStore,
    model: LOGNN,
    *,
    parent: str | None,
    held_out: Sequence[Scenario],
    training_data: dict,
    metrics: dict | None = None,
    held_out_mean_delay: float | None = None,
    activate: bool,
) -> str:
    """Publish ``model`` as a new version with its held-out figures in the manifest.

    ``held_out_mean_delay`` is computed on ``held_out`` with the default pipeline unless the
    caller already has it (a fine-tune job's validation).
    """
    if held_out_mean_delay is None:
        held_out_mean_delay = model_mean_delay(model, held_out, DEFAULT_PIPELINE)
    figures = {
        "held_out_mean_delay": held_out_mean_delay,
        "held_out_pipeline": DEFAULT_PIPELINE,
        "held_out_scenarios": len(held_out),
        **(metrics or {}),
    }
    model.eval()
    return store.publish(
        model.config.to_dict(),
        model.state_dict(),
        parent=parent,
        training_data=training_data,
        metrics=figures,
        activate=activate,
    )


REFERENCE_FILE = "reference.pt"
# The reference set: this many cells of every family, from its own seed (see reference_set).
REFERENCE_CELLS = 3
REFERENCE_SET_SEED = 20261216


def reference_set(root: Path) -> dict[str, list[Scenario]]:
    """The store's fixed reference cells of every family, which the publish gate checks every
    candidate on. Read from ``<root>/reference.pt`` (tensors only, no unpickling); a store
    without one gets it written once from the families' seeded generators, so later code
    changes to the generators cannot move it."""
    path = Path(root) / REFERENCE_FILE
    if path.is_file():
        stored = torch.load(path, map_location="cpu", weights_only=True)
        return {family: [scenario_from_arrays(cell) for cell in cells] for family, cells in stored.items()}
    cells = {family: data_reference_set(family, REFERENCE_CELLS, seed=REFERENCE_SET_SEED) for family in FAMILIES}
    Path(root).mkdir(parents=True, exist_ok=True)
    save_checkpoint({family: [scenario_arrays(cell) for cell in group] for family, group in cells.items()}, path)
    return cells


def save_checkpoint(payload: dict, path: Path) -> None:
    """``torch.save`` of ``payload``, written atomically."""
    buffer = io.BytesIO()
    torch.save(payload, buffer)
    atomic_write(path, buffer.getvalue())


def load_checkpoint(path: Path) -> dict:
    """A checkpoint written by :func:`save_checkpoint`, read without unpickling arbitrary objects."""
    return torch.load(path, map_location="cpu", weights_only=True)


def model_from_checkpoint(path: Path) -> LOGNN:
    """The LOGNN of a checkpoint file, rebuilt from the checkpoint's own config."""
    checkpoint = load_checkpoint(path)
    return LOGNN.from_checkpoint(checkpoint["config"], checkpoint["state_dict"])


def __getattr__(name: str) -> Any:
    # Checkpointing is training's (service.infra.checkpoints): imported on first use, so the
    # server, which opens the store through this module, does not import the training loop.
    if name == "Checkpointing":
        from .checkpoints import Checkpointing

        return Checkpointing
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
