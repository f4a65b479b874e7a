"""A fine-tune job trained by two data-parallel processes (LOGNN_FINETUNE_PROCESSES=2)."""

import dataclasses

import pytest

from service.core.training import DEFAULT_RECIPE
from service.jobs import JobRunner

from .test_runner import spec_for


@pytest.mark.live  # the job child and a helper rank
@pytest.mark.slow  # the job child, a helper rank, a fine-tune and its gate: about 40 s here
def test_a_two_process_fine_tune_job_trains_judges_and_publishes_at_most_once(model_store_copy, tmp_path):
    published: list[str] = []
    finished: list[str] = []

    def candidate(version: str, base: str) -> None:
        published.append(version)

    runner = JobRunner(tmp_path / "jobs", on_candidate=candidate, on_finished=finished.append)
    spec = dataclasses.replace(spec_for(model_store_copy, steps=6), niceness=0, processes=2)
    record = runner.submit(spec)
    ended = runner.wait(record.job_id, timeout=240)
    assert ended.status in ("succeeded", "rejected"), ended.error
    # Scored after every step (6 < the recipe's evaluations): early stopping may end the job
    # once ``patience`` scores have passed without a better one, not before.
    assert ended.progress.total == 6 and DEFAULT_RECIPE.patience + 1 <= ended.progress.step <= 6
    assert ended.validation.decision in ("accepted", "rejected")
    assert finished == [ended.status]
    assert model_store_copy.version_ids() == ["1", *published]  # rank 0 alone publishes
    assert len(published) == (1 if ended.status == "succeeded" else 0)
