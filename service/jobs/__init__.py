"""Background fine-tuning: the supervisor (:mod:`.runner`), the child process (:mod:`.child`)
and the job records (:mod:`.records`)."""

from .child import JobSpec
from .records import FINAL_STATUSES, JobRecord, JobStatus
from .runner import JobConflict, JobFinished, JobRunner, StoreUnwritable, UnknownJob

__all__ = [
    "FINAL_STATUSES",
    "JobConflict",
    "JobFinished",
    "JobRecord",
    "JobRunner",
    "JobSpec",
    "JobStatus",
    "StoreUnwritable",
    "UnknownJob",
]
