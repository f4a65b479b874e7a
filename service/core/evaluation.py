"""Solve, then evaluate: the one loop that scores an allocator on scenarios with the exact objective.

Training (held-out figures), fine-tuning (the publish gate) and every benchmark measure a
solver through :func:`measure`, so a figure from one of them means the same in the others.
"""

from __future__ import annotations

import math
import statistics
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import torch

from service.core.model import LOGNN
from service.core.postprocess import DEFAULT_PIPELINE, allocate
from service.core.problem import Allocation, DelayReport, Scenario, checked_report, computing_lower_bound

Allocator = Callable[[Scenario], Allocation]


@dataclass(frozen=True)
class Measurement:
    """One solver on one scenario: its exact delay report, its wall and CPU time, and the
    constraints its answer breaks (none for a feasible answer)."""

    report: DelayReport
    wall_s: float
    cpu_s: float
    problems: list[str] = field(default_factory=list)

    @property
    def feasible(self) -> bool:
        return not self.problems

    @property
    def mean_delay(self) -> float:
        return self.report.mean


def measure(solve: Allocator, scenario: Scenario) -> Measurement:
    """Run ``solve`` once on ``scenario``, then check and evaluate its answer exactly."""
    started, started_cpu = time.perf_counter(), time.process_time()
    allocation = solve(scenario)
    wall, cpu = time.perf_counter() - started, time.process_time() - started_cpu
    report, problems = checked_report(scenario, allocation)
    if report is None:
        raise ValueError(f"the solver's answer does not fit the scenario: {problems[0]}")
    return Measurement(report, wall, cpu, problems)


def measure_all(solve: Allocator, scenarios: Sequence[Scenario]) -> list[Measurement]:
    return [measure(solve, scenario) for scenario in scenarios]


def mean_of_means(measurements: Sequence[Measurement]) -> float:
    """The mean over scenarios of each scenario's mean per-user delay."""
    if not measurements:
        raise ValueError("no measurements to average")
    return statistics.mean(m.mean_delay for m in measurements)


def model_allocator(model: LOGNN, pipeline: str = DEFAULT_PIPELINE, floor: bool = True) -> Allocator:
    """The model's feasible allocation of one scenario, in the scenario's own units (with or
    without the safety floor of :func:`service.core.postprocess.decide`)."""

    def solve(scenario: Scenario) -> Allocation:
        batch = scenario.as_batch()
        with torch.no_grad():
            return allocate(model, batch, pipeline, floor).scenario(batch, 0)

    return solve


def log_ratio_score(measurements: Sequence[Measurement], scenarios: Sequence[Scenario]) -> float:
    """The mean over scenarios of log(mean delay / computing lower bound): a scale-free
    figure (lower is better) that cells in different units can be averaged on."""
    if not measurements:
        raise ValueError("no measurements to score")
    logs = []
    for measurement, scenario in zip(measurements, scenarios, strict=True):
        bound = float(computing_lower_bound(scenario.as_batch())[0])
        ratio = measurement.mean_delay / bound
        logs.append(math.log(ratio) if math.isfinite(ratio) and ratio > 0 else math.inf)
    return statistics.fmean(logs)


@dataclass(frozen=True)
class ModelFigures:
    """A model's held-out figures: the mean of the scenarios' mean delays (in their own
    units) and the scale-free :func:`log_ratio_score`."""

    mean_delay: float
    score: float


def model_figures(
    model: LOGNN, scenarios: Sequence[Scenario], pipeline: str = DEFAULT_PIPELINE, floor: bool = False
) -> ModelFigures:
    """The model's own figures on ``scenarios`` (by default without the safety floor, so the
    floor cannot hide what the network does); evaluated in eval mode, then put back."""
    if not scenarios:
        raise ValueError("model_figures needs at least one scenario")
    was_training = model.training
    model.eval()
    try:
        measurements = measure_all(model_allocator(model, pipeline, floor), scenarios)
    finally:
        model.train(was_training)
    return ModelFigures(mean_of_means(measurements), log_ratio_score(measurements, scenarios))


def model_mean_delay(
    model: LOGNN, scenarios: Sequence[Scenario], pipeline: str = DEFAULT_PIPELINE, floor: bool = False
) -> float:
    """Exact mean per-user delay of the model's allocations, averaged over ``scenarios``."""
    return model_figures(model, scenarios, pipeline, floor).mean_delay
