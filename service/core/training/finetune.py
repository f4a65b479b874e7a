"""The fine-tune recipe: how recent scenarios become a candidate model and a publish decision.

A fine-tune trains a copy of a base model on scenarios it was asked to adapt to, holds some
of them out, and compares candidate and base on those with the exact objective. The service's
fine-tune jobs run this recipe in a child process and publish when it accepts.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import statistics
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import torch

from service.core.data import Mixture
from service.core.evaluation import measure_all, model_allocator
from service.core.model import LOGNN
from service.core.postprocess import DEFAULT_PIPELINE
from service.core.problem import Scenario
from service.core.recipe import DEFAULT_RECIPE, FineTuneRecipe
from service.core.wording import counted

from .config import TrainConfig
from .distributed import ProcessGroup, World, rank_config, shard
from .loop import Callback, WeightedCells, fit


def split_held_out(scenarios: Sequence[Scenario], fraction: float, seed: int) -> tuple[list[Scenario], list[Scenario]]:
    """A seeded shuffle into (train, held out), with at least one scenario in each."""
    order = torch.randperm(len(scenarios), generator=torch.Generator().manual_seed(seed)).tolist()
    held = held_out_count(len(scenarios), fraction)
    return [scenarios[i] for i in order[held:]], [scenarios[i] for i in order[:held]]


def fine_tune_config(
    *,
    seed: int,
    threads: int,
    train_count: int,
    recipe: FineTuneRecipe = DEFAULT_RECIPE,
    replay_families: Mapping[str, float] | None = None,
) -> TrainConfig:
    """The training config of a fine-tune by ``recipe`` on ``train_count`` scenarios.

    ``replay_families`` should be the family weights the base model was trained on (its
    manifest records them, see :func:`trained_families`): replaying its own training mix
    keeps what it knew; None replays the pretraining mixture."""
    config = TrainConfig(
        steps=recipe.steps,
        learning_rate=recipe.learning_rate,
        batch_size=min(32, train_count),
        seed=seed,
        eval_every=max(1, recipe.steps // max(1, recipe.evaluations)),
        threads=threads,
        eval_pipeline=DEFAULT_PIPELINE,
        replay_ratio=recipe.replay_ratio,
        anchor_weight=recipe.anchor_weight,
        patience=recipe.patience,
    )
    if replay_families:
        config.families = dict(replay_families)
    return config


def trained_families(training_data: Mapping) -> dict[str, float] | None:
    """The family weights a model was trained on, from a manifest's ``training_data`` or a
    checkpoint's ``train_config`` (None when it does not say)."""
    config = training_data.get("train_config") or training_data
    families = config.get("families") if isinstance(config, Mapping) else None
    return dict(families) if isinstance(families, Mapping) and families else None


@dataclass(frozen=True)
class ReplaySampler:
    """A fine-tune's batches: ``batch_size`` cells drawn from the traffic, plus one group of
    the base's training mixture (``replay``) of about as many links, weighted so the replayed
    cells carry ``replay_ratio`` of the step's loss: the model keeps what it knew."""

    traffic: Sequence[Scenario]
    batch_size: int
    replay: Mixture
    replay_ratio: float

    def __call__(self, generator: torch.Generator) -> WeightedCells:
        picks = torch.randint(len(self.traffic), (min(self.batch_size, len(self.traffic)),), generator=generator)
        traffic = [self.traffic[int(i)] for i in picks]
        links = sum(cell.num_links for cell in traffic)
        replayed = dataclasses.replace(self.replay, target_links=max(1, links))(generator)
        weights = [(1 - self.replay_ratio) / len(traffic)] * len(traffic)
        weights += [self.replay_ratio / len(replayed)] * len(replayed)
        return WeightedCells(traffic + replayed, weights)


def training_batches(
    train: Sequence[Scenario], config: TrainConfig, world: World = World()
) -> Sequence[Scenario] | ReplaySampler:
    """What ``fit`` draws a fine-tune's batches from: the traffic alone (``fit`` deals a list
    out by rank itself), or with replay: this rank's share of the traffic and of each step's
    cells (:func:`.distributed.rank_config`), and a replayed group as large as its traffic."""
    if config.replay_ratio <= 0:
        return train
    share = rank_config(config, world)
    replay = Mixture(weights=config.families, target_links=1, min_cells=1, max_cells=share.batch_size)
    return ReplaySampler(shard(train, world), share.batch_size, replay, config.replay_ratio)


def held_out_count(total: int, fraction: float) -> int:
    """How many of ``total`` scenarios :func:`split_held_out` holds out."""
    return min(max(1, round(fraction * total)), total - 1)


def scenarios_needed(min_held_out: int, fraction: float, limit: int) -> int | None:
    """The fewest scenarios whose held-out part has ``min_held_out``; None above ``limit``."""
    return next((total for total in range(2, limit + 1) if held_out_count(total, fraction) >= min_held_out), None)


@dataclass(frozen=True)
class PublishGate:
    """When a fine-tuned candidate may replace its base (docs/OPERATIONS.md, "Fine-tuning").

    - at least ``min_held_out`` held-out scenarios;
    - on them, the candidate is better by at least ``margin``: the geometric mean over the
      scenarios of candidate / base mean delay is at most 1 - margin (a tie is refused);
    - on the fixed reference set, no family gets worse by more than ``tolerance`` (the same
      geometric mean per family is at most 1 + tolerance).

    Both models answer with the default pipeline and no safety floor, so the floor cannot
    hide a worse network.
    """

    min_held_out: int = 8
    margin: float = 0.01
    tolerance: float = 0.02


@dataclass(frozen=True)
class GateReport:
    """The gate's figures and decision; ``change`` is the geometric-mean delay ratio candidate
    / base (below 1: better), on the held-out set and per reference family."""

    held_out: int
    active: float
    candidate: float
    change: float
    reference: dict[str, dict[str, float]]
    accepted: bool
    reason: str

    def as_record(self) -> dict:
        """The job record's ``validation`` (JSON: no NaN or Infinity, those become None)."""

        def clean(value: float) -> float | None:
            return value if math.isfinite(value) else None

        return {
            "active": clean(self.active),
            "candidate": clean(self.candidate),
            "held_out": self.held_out,
            "change": clean(self.change),
            "decision": "accepted" if self.accepted else "rejected",
            "reason": self.reason,
            "reference": {
                family: {key: clean(value) for key, value in figures.items()}
                for family, figures in self.reference.items()
            },
        }


def _delays(model: LOGNN, scenarios: Sequence[Scenario]) -> list[float]:
    """Each scenario's exact mean delay under the model's own answer (no floor)."""
    return [m.mean_delay for m in measure_all(model_allocator(model, DEFAULT_PIPELINE, floor=False), scenarios)]


def geometric_change(candidate: Sequence[float], active: Sequence[float]) -> float:
    """exp(mean log(candidate / active)) over paired delays; inf when the candidate has an
    infinite or non-positive delay where the base does not."""
    logs = []
    for mine, theirs in zip(candidate, active, strict=True):
        if not (math.isfinite(mine) and mine > 0):
            return math.inf
        logs.append(math.log(mine / theirs) if math.isfinite(theirs) and theirs > 0 else -math.inf)
    return math.exp(statistics.fmean(logs)) if logs else math.nan


def judge(
    base: LOGNN,
    candidate: LOGNN,
    held_out: Sequence[Scenario],
    reference: Mapping[str, Sequence[Scenario]],
    gate: PublishGate,
) -> GateReport:
    """Apply ``gate`` to ``candidate`` against ``base`` (see :class:`PublishGate`)."""
    for model in (base, candidate):
        model.eval()
    base_delays, candidate_delays = _delays(base, held_out), _delays(candidate, held_out)
    active, mine = statistics.fmean(base_delays), statistics.fmean(candidate_delays)
    change = geometric_change(candidate_delays, base_delays)
    figures: dict[str, dict[str, float]] = {}
    for family, cells in reference.items():
        theirs, ours = _delays(base, cells), _delays(candidate, cells)
        figures[family] = {
            "active": statistics.fmean(theirs),
            "candidate": statistics.fmean(ours),
            "change": geometric_change(ours, theirs),
        }
    reason, accepted = gate_decision(change, figures, gate)
    return GateReport(len(held_out), active, mine, change, figures, accepted, reason)


def gate_decision(change: float, reference: dict[str, dict[str, float]], gate: PublishGate) -> tuple[str, bool]:
    if not math.isfinite(change):
        return f"the candidate's held-out delays are not finite (change {change}): training diverged", False
    if change > 1 - gate.margin:
        return (
            f"not better by the margin: held-out delay x{change:.4f} of the base's, the gate needs "
            f"x{1 - gate.margin:.4f} or less"
        ), False
    worse = {
        family: figures["change"]
        for family, figures in reference.items()
        if not figures["change"] <= 1 + gate.tolerance
    }
    if worse:
        listed = ", ".join(f"{family} x{value:.4f}" for family, value in sorted(worse.items()))
        return f"regresses on the reference set beyond x{1 + gate.tolerance:.4f}: {listed}", False
    return f"held-out delay x{change:.4f} of the base's, no reference family worse than x{1 + gate.tolerance:.4f}", True


@dataclass(frozen=True)
class FineTuneOutcome:
    """The trained candidate, the gate's report, the best step of training and the family
    weights it replayed (those the base was trained on)."""

    candidate: LOGNN
    report: GateReport
    best_step: int | None
    families: Mapping[str, float]

    @property
    def accepted(self) -> bool:
        return self.report.accepted


def fine_tune(
    base: LOGNN,
    train: Sequence[Scenario],
    held_out: Sequence[Scenario],
    config: TrainConfig,
    callbacks: Sequence[Callback] = (),
    reference: Mapping[str, Sequence[Scenario]] | None = None,
    gate: PublishGate = PublishGate(),
    group: ProcessGroup | None = None,
) -> FineTuneOutcome:
    """Train a copy of ``base`` on ``train`` and judge it with ``gate`` on ``held_out`` and the
    ``reference`` cells. Too few held-out scenarios are refused before any training.

    With a ``group`` of K processes every rank calls this alike: the training is
    data-parallel (:func:`fit`), and every rank then judges the same candidate, so all return
    the same outcome; the caller publishes from rank 0 alone."""
    candidate = copy.deepcopy(base)
    if len(held_out) < gate.min_held_out:
        reason = f"{counted(len(held_out), 'held-out scenario')}, the gate needs at least {gate.min_held_out}"
        report = GateReport(len(held_out), math.nan, math.nan, math.nan, {}, False, reason)
        return FineTuneOutcome(candidate, report, None, config.families)
    world = group.world if group is not None else World()
    batches = training_batches(train, config, world)
    result = fit(candidate, batches, config, validation=held_out, callbacks=callbacks, group=group)
    candidate.load_state_dict(result.best_state)
    report = judge(base, candidate, held_out, reference or {}, gate)
    return FineTuneOutcome(candidate, report, result.best_metrics.get("step"), config.families)
