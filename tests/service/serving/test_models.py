"""The model holder: readiness waits for the model and nothing else; each version gets its engine."""

from service.core.compiled_forward import CompiledForward
from service.core.model import LOGNN, LOGNNConfig
from service.infra.metrics import Metrics
from service.infra.settings import Settings
from service.serving.models import ModelHolder, inference_engine


def test_the_model_is_ready_before_what_follows_readiness_starts(model_store_copy):
    settings = Settings(model_store=model_store_copy.root, warmup_sizes=[(6, 2)])
    holder = ModelHolder(settings, model_store_copy, Metrics())
    seen = []
    try:
        holder.load_and_warm_up(lambda version: seen.append((version, holder.ready)), "local-search")
    finally:
        holder.shutdown()
    assert seen == [(model_store_copy.active_version(), True)]


def test_each_loaded_version_answers_through_the_engine_the_setting_names(model_store_copy):
    served = {}
    for setting in ("compiled", "torch"):
        settings = Settings(model_store=model_store_copy.root, warmup_sizes=[(6, 2)], inference=setting)
        holder = ModelHolder(settings, model_store_copy, Metrics())
        try:
            holder.load_and_warm_up(lambda version: None, "local-search")
            serving = holder.serving
        finally:
            holder.shutdown()
        assert serving is not None and isinstance(serving.model, LOGNN)
        served[setting] = serving
    assert isinstance(served["compiled"].engine, CompiledForward)
    assert served["torch"].engine is served["torch"].model


def test_a_config_the_compiled_engine_does_not_cover_is_answered_by_torch():
    model = LOGNN(LOGNNConfig(link_messages=True)).eval()
    assert inference_engine(model, "compiled") is model
    covered = LOGNN(LOGNNConfig()).eval()
    assert isinstance(inference_engine(covered, "compiled"), CompiledForward)
    assert inference_engine(covered, "torch") is covered
