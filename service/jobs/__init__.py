"""Background fine-tuning: the supervisor (:mod:`.runner`), the child process (:mod:`.child`),
the job records (:mod:`.records`) and a job's spec and gate from the settings (:mod:`.specs`).

The names below are imported on first use: the request schema reads :mod:`.records`, and
importing this package must not pull torch in through :mod:`.child` for it (tests/test_torch_free.py).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from .child import JobSpec
    from .records import FINAL_STATUSES, JobRecord, JobStatus
    from .runner import JobConflict, JobFinished, JobRunner, StoreUnwritable, UnknownJob
    from .specs import TooFewScenarios, finetune_spec, publish_gate

_HOMES = {
    "JobSpec": "child",
    "FINAL_STATUSES": "records",
    "JobRecord": "records",
    "JobStatus": "records",
    "JobConflict": "runner",
    "JobFinished": "runner",
    "JobRunner": "runner",
    "StoreUnwritable": "runner",
    "UnknownJob": "runner",
    "TooFewScenarios": "specs",
    "finetune_spec": "specs",
    "publish_gate": "specs",
}

__all__ = [
    "FINAL_STATUSES",
    "JobConflict",
    "JobFinished",
    "JobRecord",
    "JobRunner",
    "JobSpec",
    "JobStatus",
    "StoreUnwritable",
    "TooFewScenarios",
    "UnknownJob",
    "finetune_spec",
    "publish_gate",
]


def __getattr__(name: str) -> Any:
    if name not in _HOMES:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f".{_HOMES[name]}", __name__), name)
