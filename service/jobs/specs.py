"""A fine-tune job's spec and publish gate, built from a request's scenarios, recent traffic and the settings."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

from service.core.problem import Scenario
from service.core.training import PublishGate, held_out_count, scenarios_needed, split_held_out
from service.infra.settings import Settings

from .child import JobSpec


class TooFewScenarios(ValueError):
    """Too few scenarios: fewer than two in all (nothing both to train on and to hold out), or a
    held-out part under the publish gate's minimum (the job could only be rejected)."""


def publish_gate(settings: Settings) -> PublishGate:
    """The gate a candidate must pass to be published (LOGNN_FINETUNE_MIN_HELD_OUT, _MARGIN,
    _REFERENCE_TOLERANCE)."""
    return PublishGate(settings.finetune_min_held_out, settings.finetune_margin, settings.finetune_reference_tolerance)


def finetune_spec(
    settings: Settings,
    base_version: str,
    from_body: Sequence[Scenario],
    from_traffic: Sequence[Scenario] = (),
    traffic_sources: Mapping[str, object] | None = None,
    *,
    steps: int,
    learning_rate: float,
    seed: int,
) -> JobSpec:
    """The job that fine-tunes ``base_version`` on the body's scenarios, then the recent
    traffic's, at most LOGNN_FINETUNE_MAX_SCENARIOS in all, split into trained-on and held-out
    parts by ``seed``. ``traffic_sources`` says where the traffic came from (the job record's
    ``data`` carries it). Raises :class:`TooFewScenarios`."""
    scenarios = [*from_body, *from_traffic][: settings.finetune_max_scenarios]
    if len(scenarios) < 2:
        raise TooFewScenarios(
            f"fine-tuning needs at least 2 scenarios, got {len(scenarios)} "
            f"({len(from_body)} in the body, {len(from_traffic)} from recent traffic)"
        )
    _check_held_out(settings, len(scenarios), len(from_body), len(from_traffic))
    train, held_out = split_held_out(scenarios, settings.finetune_holdout_fraction, seed)
    data = {
        "from_body": len(from_body),
        "from_recent_traffic": len(from_traffic),
        "train": len(train),
        "held_out": len(held_out),
        **(traffic_sources or {}),
    }
    return JobSpec(
        store_root=str(settings.model_store),
        base_version=base_version,
        train=train,
        held_out=held_out,
        steps=steps,
        learning_rate=learning_rate,
        seed=seed,
        threads=settings.finetune_threads,
        data=data,
        niceness=settings.finetune_niceness,
        gate=publish_gate(settings),
        processes=settings.finetune_processes,
    )


def _check_held_out(settings: Settings, total: int, from_body: int, from_traffic: int) -> None:
    """Refuse a job whose held-out part would be under the gate's minimum, naming both counts
    and the scenarios that would do."""
    minimum, fraction = settings.finetune_min_held_out, settings.finetune_holdout_fraction
    held = held_out_count(total, fraction)
    if held >= minimum:
        return
    needed = scenarios_needed(minimum, fraction, settings.finetune_max_scenarios)
    advice = (
        f"send at least {needed} scenarios"
        if needed is not None
        else f"no request of at most {settings.finetune_max_scenarios} scenarios can (LOGNN_FINETUNE_MAX_SCENARIOS)"
    )
    raise TooFewScenarios(
        f"the publish gate needs at least {minimum} held-out scenarios (LOGNN_FINETUNE_MIN_HELD_OUT), "
        f"this job would hold out {held} of {total} ({from_body} in the body, {from_traffic} from recent "
        f"traffic; LOGNN_FINETUNE_HOLDOUT_FRACTION {fraction:g}): {advice}"
    )
