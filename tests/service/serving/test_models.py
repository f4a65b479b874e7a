"""The model holder: readiness waits for the model and nothing else."""

from service.infra.metrics import Metrics
from service.infra.settings import Settings
from service.serving.models import ModelHolder


def test_the_model_is_ready_before_what_follows_readiness_starts(model_store_copy):
    settings = Settings(model_store=model_store_copy.root, warmup_sizes=[(6, 2)])
    holder = ModelHolder(settings, model_store_copy, Metrics())
    seen = []
    try:
        holder.load_and_warm_up(lambda version: seen.append((version, holder.ready)), "local-search")
    finally:
        holder.shutdown()
    assert seen == [(model_store_copy.active_version(), True)]
