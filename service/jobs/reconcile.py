"""Job records made to agree with the store after a crash (docs/RELIABILITY.md, "Nothing left behind").

A fine-tune child that had committed to publishing finishes its publish even when the service
dies meanwhile (:func:`service.infra.lifeline.finishing`), and its manifest names the job
(``training_data.job_id``). So at start-up a version may exist whose job's record still says
``running``, or ``failed`` as lost: the record is made ``succeeded`` with that version, and a
note that it was published after the service stopped (and is not active until activated).
"""

from __future__ import annotations

import logging
from collections.abc import Mapping

from model_store import ModelStore, StoreError

from .records import JobRecord, now

log = logging.getLogger(__name__)


def published_by_job(store: ModelStore) -> dict[str, str]:
    """job id → the version it published, for every readable version whose manifest names one."""
    published = {}
    for version in store.version_ids():
        try:
            job_id = store.manifest(version).get("training_data", {}).get("job_id")
        except StoreError:  # a corrupt version is the store's to report, not a job's
            continue
        if isinstance(job_id, str):
            published[job_id] = version
    return published


def reconcile(record: JobRecord, published: Mapping[str, str], stopped: str) -> bool:
    """Settle ``record`` after a restart of the ``stopped`` process ("service" or "writer");
    True when it changed. A record whose job published a version names it; any other record
    left ``running`` (or ``queued``, where nobody will run it) is ``failed`` as lost. A record
    that already names its version (one whose activation failed, say) is left as it is."""
    version = published.get(record.job_id)
    if version is not None and record.model_version is None:
        record.status, record.model_version = "succeeded", version
        record.finished_at = record.finished_at or now()
        record.error = (
            f"published as version {version} after the {stopped} stopped; not activated "
            f"(POST /models/{version}/activate serves it)"
        )
        log.warning("fine-tune job %s: version %s was published after the %s stopped", record.job_id, version, stopped)
        return True
    if record.finished:
        return False
    lost = record.status
    record.status, record.finished_at = "failed", now()
    record.error = f"lost: the {stopped} stopped while this job was {lost}"
    log.warning(
        "fine-tune job %s was lost when the %s stopped", record.job_id, stopped, extra={"job_id": record.job_id}
    )
    return True
