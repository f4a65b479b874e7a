"""Solve, then evaluate: the one path that scores an allocation with the exact objective.

:func:`check` scores one allocation (the exact delay report, the broken constraints and
whether float64 holds the delays in the cell's own units); :func:`measure` times a solver and
checks its answer. Serving (every answer), training (held-out figures), fine-tuning (the
publish gate), the quality sampler and every benchmark score through them, so a figure from
one of them means the same in the others.
"""

from __future__ import annotations

import math
import statistics
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace

import torch

from service.core.model import LOGNN
from service.core.postprocess import DEFAULT_PIPELINE, Scorer, allocate
from service.core.problem import (
    Allocation,
    Batch,
    DelayReport,
    NumericalRangeError,
    Scenario,
    checked_report,
    computing_lower_bound,
    delay_range_error,
)

Allocator = Callable[[Scenario], Allocation]


@dataclass(frozen=True)
class Measurement:
    """One allocation of one scenario, scored: its exact delay report (None only when its
    shapes do not fit the scenario), the constraints it breaks (none for a feasible answer),
    the range error when float64 cannot hold its delays in the cell's own units, the wall
    and CPU time of the solve that produced it, and the wall time of this check (each 0 when
    it was not timed)."""

    report: DelayReport | None
    problems: list[str] = field(default_factory=list)
    out_of_range: NumericalRangeError | None = None
    wall_s: float = 0.0
    cpu_s: float = 0.0
    check_s: float = 0.0

    @property
    def feasible(self) -> bool:
        return not self.problems

    @property
    def servable(self) -> bool:
        """Feasible with delays that float64 holds: an answer the service may return."""
        return self.report is not None and not self.problems and self.out_of_range is None

    @property
    def mean_delay(self) -> float:
        if self.report is None:
            raise ValueError(f"the allocation does not fit the scenario: {self.problems[0]}")
        return self.report.mean


def check(scenario: Scenario, allocation: Allocation, wall_s: float = 0.0, cpu_s: float = 0.0) -> Measurement:
    """Score ``allocation`` exactly, in float64: one evaluation gives the delays and every
    broken constraint (:func:`checked_report`); then whether the delays are representable."""
    report, problems = checked_report(scenario, allocation.to(torch.float64))
    out_of_range = delay_range_error(report) if report is not None else None
    return Measurement(report, problems, out_of_range, wall_s, cpu_s)


def check_batch(batch: Batch, allocation: Allocation) -> list[Measurement]:
    """:func:`check` of every scenario of ``batch`` against its part of ``allocation``, an
    answer for the whole batch (a batched solver's, say), in the batch's order."""
    return [check(batch.scenario(index), allocation.scenario(batch, index)) for index in range(batch.num_scenarios)]


def measure(solve: Allocator, scenario: Scenario) -> Measurement:
    """Run ``solve`` once on ``scenario``, then :func:`check` its answer (timing both);
    raises ValueError when the answer's shapes do not fit the scenario (a solver bug, not a
    finding)."""
    started, started_cpu = time.perf_counter(), time.process_time()
    allocation = solve(scenario)
    solved, solved_cpu = time.perf_counter(), time.process_time()
    measurement = check(scenario, allocation, solved - started, solved_cpu - started_cpu)
    if measurement.report is None:
        raise ValueError(f"the solver's answer does not fit the scenario: {measurement.problems[0]}")
    return replace(measurement, check_s=time.perf_counter() - solved)


def measure_all(solve: Allocator, scenarios: Sequence[Scenario]) -> list[Measurement]:
    return [measure(solve, scenario) for scenario in scenarios]


def mean_of_means(measurements: Sequence[Measurement]) -> float:
    """The mean over scenarios of each scenario's mean per-user delay."""
    if not measurements:
        raise ValueError("no measurements to average")
    return statistics.mean(m.mean_delay for m in measurements)


def model_allocator(model: Scorer, pipeline: str = DEFAULT_PIPELINE, floor: bool = True) -> Allocator:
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
