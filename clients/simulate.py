"""An edge controller driving the service over a dynamic MEC cell (``lognn simulate``).

The cell is :class:`clients.mec_cell.MecCell`. Every slot the controller calls ``/allocate``
with the previous slot's association as ``warm_start``; on sampled slots it also asks the
reference solver (``local-search``) for the same cell and tracks the relative gap, and times
``lognn-refine`` started cold and warm. When the recent gap passes a threshold, or on a
schedule, it starts ``/finetune`` on the last cells it has seen and, by default, waits for the
job and keeps going, so the record shows the gap before and after a new version. An optional
regime shift (``shift_at``) changes the cell's physics mid-run to provoke such a gap.
"""

from __future__ import annotations

import csv
import math
import statistics
import time
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import TYPE_CHECKING, Any

from clients.errors import Conflict, InvalidRequest, Unavailable, WaitTimeout

# The cell needs numpy (the simulate extra), and the CLI imports this module without it; the
# client and the models are imported when the controller runs, not when `lognn` builds its parser.
if TYPE_CHECKING:
    from clients.client import LognnClient
    from clients.mec_cell import MecCell
    from clients.models import AllocateRequest, Job

MAX_STEPS = 100_000
# The physics after a regime shift: harsher propagation than the default cell's.
SHIFTED_PHYSICS: dict[str, float] = {"path_loss_exponent": 3.4, "shadowing_db": 9.0}


@dataclass(frozen=True)
class ControllerConfig:
    """How the controller samples comparisons and when it fine-tunes; every loop is bounded."""

    steps: int = 80
    solver: str = "lognn"
    reference_solver: str = "local-search"
    # The reference's time budget (ms): local search stops at its local optimum well before
    # this, so the gap does not depend on the machine's load (the service's own 0.3 s default
    # cut it short on a busy machine, and the gap swung by 10%).
    reference_budget_ms: float = 5000.0
    compare_every: int = 5
    gap_threshold: float = 0.10
    gap_window: int = 3
    finetune_every: int = 0
    finetune_steps: int | None = None  # None: the service's default
    finetune_learning_rate: float | None = None  # None: the service's default
    max_finetunes: int = 3
    cooldown: int = 5
    # The fine-tune trains on the last ``finetune_cells`` cells; it starts only once it has
    # ``min_finetune_cells`` (the publish gate holds a quarter out and needs 8 of them).
    finetune_cells: int = 64
    min_finetune_cells: int = 32
    wait_for_finetune: bool = True
    final_wait_s: float = 600.0  # a default job (300 steps) takes minutes on a busy 2-core machine
    poll_interval_s: float = 0.5
    slot_interval_s: float = 0.0
    warm_start: bool = True
    # On compared slots: lognn-refine cold and warm-started, with this budget (ms).
    compare_refine: bool = True
    refine_budget_ms: float = 1000.0
    shift_at: int = 0

    def __post_init__(self) -> None:
        if not 1 <= self.steps <= MAX_STEPS:
            raise ValueError(f"steps must be within 1..{MAX_STEPS}")
        if min(self.compare_every, self.finetune_every, self.max_finetunes, self.cooldown) < 0 or self.gap_window < 1:
            raise ValueError("compare_every, finetune_every, max_finetunes, cooldown must be >= 0, gap_window >= 1")
        if not 0 < self.reference_budget_ms <= 600_000:
            raise ValueError("reference_budget_ms must be within (0, 600000]")
        if not 2 <= self.min_finetune_cells <= self.finetune_cells:
            raise ValueError("min_finetune_cells must be within 2..finetune_cells")


@dataclass
class SlotRecord:
    """One row of the CSV."""

    slot: int
    users: int
    servers: int
    links: int
    local_cpus: int
    unserved: int
    delay_mean: float
    delay_max: float
    reference_delay: float
    gap: float
    inference_ms: float
    round_trip_ms: float
    model_version: str
    solver: str
    refine_cold_delay: float = math.nan
    refine_cold_ms: float = math.nan
    refine_warm_delay: float = math.nan
    refine_warm_ms: float = math.nan
    event: str = ""


@dataclass
class FinetuneEvent:
    job_id: str
    reason: str
    start_slot: int
    end_slot: int | None = None
    status: str = "queued"
    validation_active: float | None = None
    validation_candidate: float | None = None
    model_version: str | None = None

    @property
    def finished(self) -> bool:
        return self.end_slot is not None


def _nan_mean(values: list[float]) -> float:
    kept = [v for v in values if not math.isnan(v)]
    return statistics.fmean(kept) if kept else math.nan


@dataclass
class SimulationResult:
    records: list[SlotRecord] = field(default_factory=list)
    finetunes: list[FinetuneEvent] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    final_model_version: str | None = None
    shift_at: int = 0

    def first_publish_slot(self) -> int | None:
        """The slot on which the first fine-tune that published ended."""
        return next((e.end_slot for e in self.finetunes if e.status == "succeeded" and e.finished), None)

    def phases(self) -> list[tuple[str, int, int]]:
        """(name, first slot, end slot) of the run's phases, cut where the regime shifts and
        after the slot on which the first publish ended: "before the shift", "after the shift",
        "after the publish" (in the order they happened; "the run" when neither did)."""
        end = len(self.records)
        cuts = []
        if 0 < self.shift_at < end:
            cuts.append((self.shift_at, "after the shift"))
        published = self.first_publish_slot()
        if published is not None and published + 1 < end:
            cuts.append((published + 1, "after the publish"))
        cuts.sort()
        first = "the run" if not cuts else "before the shift" if self.shift_at else "before the publish"
        starts = [(0, first), *cuts]
        stops = [start for start, _ in cuts] + [end]
        return [(name, start, stop) for (start, name), stop in zip(starts, stops, strict=True) if stop > start]

    def gap_by_phase(self) -> dict[str, float]:
        """The mean gap to the reference solver over the compared slots of each phase."""
        figures = {}
        for name, start, stop in self.phases():
            figures[name] = _nan_mean([r.gap for r in self.records[start:stop]])
        return figures

    def gap_by_version(self) -> dict[str, float]:
        """The mean gap to the reference solver of the slots each model version answered."""
        versions: dict[str, list[float]] = {}
        for record in self.records:
            if not math.isnan(record.gap):
                versions.setdefault(record.model_version, []).append(record.gap)
        return {version: statistics.fmean(gaps) for version, gaps in versions.items()}

    def warm_start_figures(self) -> dict[str, float]:
        """lognn-refine warm against cold on the compared slots: median time ratio, the share of
        slots where the warm answer was at least as good, and both mean delays."""
        pairs = [r for r in self.records if not (math.isnan(r.refine_cold_ms) or math.isnan(r.refine_warm_ms))]
        if not pairs:
            return {}
        return {
            "slots": len(pairs),
            "median_cold_ms": statistics.median(r.refine_cold_ms for r in pairs),
            "median_warm_ms": statistics.median(r.refine_warm_ms for r in pairs),
            "median_time_ratio": statistics.median(r.refine_warm_ms / r.refine_cold_ms for r in pairs),
            "warm_no_worse": sum(r.refine_warm_delay <= r.refine_cold_delay * (1 + 1e-9) for r in pairs) / len(pairs),
            "mean_cold_delay": _nan_mean([r.refine_cold_delay for r in pairs]),
            "mean_warm_delay": _nan_mean([r.refine_warm_delay for r in pairs]),
        }

    def summary(self) -> dict[str, object]:
        delays = [r.delay_mean for r in self.records]
        gaps = [r.gap for r in self.records if not math.isnan(r.gap)]
        return {
            "slots": len(self.records),
            "median_delay": statistics.median(delays) if delays else math.nan,
            "median_inference_ms": statistics.median(r.inference_ms for r in self.records) if delays else math.nan,
            "mean_gap": statistics.fmean(gaps) if gaps else math.nan,
            "mean_gap_by_version": self.gap_by_version(),
            "mean_gap_by_phase": self.gap_by_phase(),
            "unserved_user_slots": sum(r.unserved for r in self.records),
            "warm_start": self.warm_start_figures(),
            "finetunes": [f"{e.job_id}:{e.status}" for e in self.finetunes],
            "final_model_version": self.final_model_version,
        }


class EdgeController:
    """The controller loop: allocate every slot, compare on samples, fine-tune when it pays."""

    def __init__(
        self,
        client: LognnClient,
        cell: MecCell,
        config: ControllerConfig,
        on_slot: Callable[[SlotRecord], None] | None = None,
        on_note: Callable[[str], None] | None = None,
    ) -> None:
        self.client, self.cell, self.config = client, cell, config
        self.on_slot, self.on_note = on_slot, on_note
        self.result = SimulationResult(shift_at=config.shift_at)
        self._gaps: list[float] = []
        self._job: FinetuneEvent | None = None
        self._last_job_end = -math.inf
        self._compare = config.compare_every > 0
        self._compare_refine = config.compare_refine
        self._finetune = True
        self._previous: dict[str, str | None] | None = None
        self._cells: deque[AllocateRequest] = deque(maxlen=config.finetune_cells)

    def run(self) -> SimulationResult:
        for slot in range(self.config.steps):
            if slot:
                self.cell.step()
                if self.config.slot_interval_s:
                    time.sleep(self.config.slot_interval_s)
            if self.config.shift_at and slot == self.config.shift_at:
                self.cell.reconfigure(**SHIFTED_PHYSICS)
                self._note(f"slot {slot}: regime shift {SHIFTED_PHYSICS}")
            record = self._allocate_slot(slot)
            self._poll_job(slot, record)
            self._maybe_finetune(slot, record)
            self.result.records.append(record)
            if self.on_slot:
                self.on_slot(record)
        self._finish_job()
        self.result.final_model_version = self.client.active_model().version
        return self.result

    def _note(self, text: str) -> None:
        self.result.notes.append(text)
        if self.on_note:
            self.on_note(text)

    def _allocate_slot(self, slot: int) -> SlotRecord:
        request = self.cell.request()
        self._cells.append(request)
        warm = self._previous if self.config.warm_start else None
        started = time.perf_counter()
        answer = self.client.allocate(request, solver=self.config.solver, warm_start=warm)
        round_trip_ms = (time.perf_counter() - started) * 1000
        record = SlotRecord(
            slot=slot,
            users=len(request.users),
            servers=len(request.servers),
            links=len(request.links or []),
            local_cpus=sum(user.local_cpu is not None for user in request.users),
            unserved=len(answer.unserved),
            delay_mean=answer.predicted_delay.mean,
            delay_max=answer.predicted_delay.max,
            reference_delay=math.nan,
            gap=math.nan,
            inference_ms=answer.inference_ms,
            round_trip_ms=round_trip_ms,
            model_version=answer.model_version or "none",
            solver=answer.solver,
        )
        if self._compare and slot % self.config.compare_every == 0:
            self._compare_with_reference(request, record)
            if self._compare_refine and self._previous is not None:
                self._compare_warm_and_cold(request, record, self._previous)
        self._previous = answer.association()
        return record

    def _compare_with_reference(self, request: AllocateRequest, record: SlotRecord) -> None:
        try:
            reference = self.client.allocate(
                request, solver=self.config.reference_solver, time_budget_ms=self.config.reference_budget_ms
            )
        except InvalidRequest as error:
            self._compare = False
            self._note(f"comparison off: the service refused solver {self.config.reference_solver!r} ({error.message})")
            return
        record.reference_delay = reference.predicted_delay.mean
        record.gap = record.delay_mean / record.reference_delay - 1
        self._gaps = ([*self._gaps, record.gap])[-self.config.gap_window :]

    def _compare_warm_and_cold(
        self, request: AllocateRequest, record: SlotRecord, previous: dict[str, str | None]
    ) -> None:
        """lognn-refine on this slot's cell, cold and warm-started from the previous slot."""
        budget = self.config.refine_budget_ms
        try:
            cold = self.client.allocate(request, solver="lognn-refine", time_budget_ms=budget)
            warm = self.client.allocate(request, solver="lognn-refine", time_budget_ms=budget, warm_start=previous)
        except InvalidRequest as error:
            self._compare_refine = False
            self._note(f"warm-start comparison off: the service refused lognn-refine ({error.message})")
            return
        record.refine_cold_delay, record.refine_cold_ms = cold.predicted_delay.mean, cold.inference_ms
        record.refine_warm_delay, record.refine_warm_ms = warm.predicted_delay.mean, warm.inference_ms

    def _trigger_reason(self, slot: int) -> str | None:
        config = self.config
        if not self._finetune or self._job is not None or len(self.result.finetunes) >= config.max_finetunes:
            return None
        if slot - self._last_job_end <= config.cooldown or len(self._cells) < config.min_finetune_cells:
            return None
        if config.finetune_every and slot > 0 and slot % config.finetune_every == 0:
            return "schedule"
        if len(self._gaps) == config.gap_window:
            recent = statistics.fmean(self._gaps)
            if recent > config.gap_threshold:
                return f"gap {recent:.1%} > {config.gap_threshold:.1%}"
        return None

    def _maybe_finetune(self, slot: int, record: SlotRecord) -> None:
        reason = self._trigger_reason(slot)
        if reason is None:
            return
        from clients.models import FinetuneRequest

        request = FinetuneRequest(
            scenarios=list(self._cells),
            use_recent_traffic=False,
            steps=self.config.finetune_steps,
            learning_rate=self.config.finetune_learning_rate,
        )
        try:
            accepted = self.client.finetune(request)
        except (Conflict, Unavailable) as error:
            self._last_job_end = slot
            self._note(f"slot {slot}: fine-tune not started, retrying after the cooldown ({error.message})")
            return
        except InvalidRequest as error:
            self._finetune = False
            self._note(f"slot {slot}: fine-tuning off, the service refused the request ({error.message})")
            return
        self._job = FinetuneEvent(job_id=accepted.job_id, reason=reason, start_slot=slot)
        self.result.finetunes.append(self._job)
        record.event = _join(record.event, f"finetune {accepted.job_id} started ({reason}, {len(self._cells)} cells)")
        if self.config.wait_for_finetune:
            self._wait_for_job(slot, record)

    def _wait_for_job(self, slot: int, record: SlotRecord) -> None:
        """Block until the job ends (bounded by ``final_wait_s``), so the next slots run on its outcome."""
        assert self._job is not None
        try:
            job = self.client.wait_for_job(
                self._job.job_id, poll_interval=self.config.poll_interval_s, timeout=self.config.final_wait_s
            )
        except WaitTimeout as timeout:
            self._note(f"finetune {self._job.job_id} still {timeout.job.status} after {self.config.final_wait_s:g} s")
            return
        self._settle(job, slot, record)

    def _poll_job(self, slot: int, record: SlotRecord) -> None:
        if self._job is not None:
            self._settle(self.client.get_job(self._job.job_id), slot, record)

    def _settle(self, job: Job, slot: int, record: SlotRecord) -> None:
        event = self._job
        assert event is not None
        event.status = job.status
        if not job.finished:
            return
        event.end_slot = slot
        event.validation_active, event.validation_candidate = job.validation.active, job.validation.candidate
        event.model_version = job.model_version
        outcome = f" -> version {job.model_version}" if job.status == "succeeded" else ""
        detail = f" ({job.error})" if job.status == "rejected" and job.error else ""
        record.event = _join(record.event, f"finetune {job.job_id} {job.status}{outcome}{detail}")
        self._job, self._last_job_end, self._gaps = None, slot, []

    def _finish_job(self) -> None:
        """Bounded wait for a job still running when the slots run out, so its outcome is reported.

        The outcome is written on the last slot's record and announced as a note.
        """
        if self._job is None:
            return
        try:
            job = self.client.wait_for_job(
                self._job.job_id, poll_interval=self.config.poll_interval_s, timeout=self.config.final_wait_s
            )
        except WaitTimeout as timeout:
            self._note(f"finetune {self._job.job_id} still {timeout.job.status} after {self.config.final_wait_s:g} s")
            return
        last = self.result.records[-1]
        self._settle(job, last.slot, last)
        self._note(f"after the last slot: {last.event}")


def _join(existing: str, text: str) -> str:
    return f"{existing}; {text}" if existing else text


def write_csv(records: list[SlotRecord], path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=[f.name for f in fields(SlotRecord)])
        writer.writeheader()
        writer.writerows(asdict(record) for record in records)


OUTCOME_COLOURS = {"succeeded": "tab:green", "rejected": "tab:orange"}


def _mark_finetunes(axis: Any, result: SimulationResult, label: bool) -> None:
    for event in result.finetunes:
        axis.axvline(event.start_slot, color="grey", linestyle="--", linewidth=1)
        if event.finished:
            axis.axvline(
                event.end_slot,
                color=OUTCOME_COLOURS.get(event.status, "tab:red"),
                linewidth=1.5,
                label=f"finetune {event.job_id} {event.status}" if label else None,
            )


PHASE_COLOURS = {"after the shift": "tab:red", "after the publish": "tab:green"}


def _mark_phases(axis: Any, result: SimulationResult) -> None:
    """Each phase's mean gap as a level over its slots, and the regime shift as a line."""
    if result.shift_at:
        axis.axvline(result.shift_at, color="tab:red", linestyle=":", linewidth=1.5)
    gaps = result.gap_by_phase()
    for name, start, stop in result.phases():
        if not math.isnan(gaps[name]):
            axis.hlines(
                100 * gaps[name],
                start,
                stop - 1,
                colors=PHASE_COLOURS.get(name, "tab:grey"),
                linewidth=3,
                alpha=0.6,
                label=f"{name}: mean {gaps[name]:+.1%}",
            )


def plot(result: SimulationResult, path: Path) -> None:
    """Delay over time (with reference-solver samples), the gap to the reference per model
    version and per phase (before the shift, after it, after the publish; the shift dotted),
    and inference latency with the fleet size; fine-tunes marked on every panel."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    slots = [r.slot for r in result.records]
    figure, (delay_axis, gap_axis, latency_axis) = plt.subplots(
        3, 1, sharex=True, figsize=(10, 8), gridspec_kw={"height_ratios": [3, 2, 1]}
    )
    delay_axis.plot(slots, [r.delay_mean for r in result.records], label="service mean delay", color="tab:blue")
    sampled = [r for r in result.records if not math.isnan(r.reference_delay)]
    if sampled:
        delay_axis.scatter(
            [r.slot for r in sampled],
            [r.reference_delay for r in sampled],
            marker="x",
            color="black",
            label="local-search (sampled)",
            zorder=3,
        )
    _mark_finetunes(delay_axis, result, label=True)
    delay_axis.set_ylabel("mean delay per user (s)")
    delay_axis.set_title("Edge controller over a dynamic MEC cell (dashed: fine-tune started)")
    delay_axis.legend(loc="upper right", fontsize="small")
    for version, gap in result.gap_by_version().items():
        points = [r for r in sampled if r.model_version == version]
        gap_axis.plot(
            [r.slot for r in points], [100 * r.gap for r in points], marker="o", label=f"v{version}: mean {gap:+.1%}"
        )
    gap_axis.axhline(0, color="black", linewidth=0.5)
    _mark_finetunes(gap_axis, result, label=False)
    _mark_phases(gap_axis, result)
    gap_axis.set_ylabel("gap to local-search (%)")
    if sampled:
        gap_axis.legend(loc="upper right", fontsize="small")
    latency_axis.plot(slots, [r.inference_ms for r in result.records], color="tab:purple", label="inference")
    latency_axis.plot(slots, [r.round_trip_ms for r in result.records], color="tab:grey", label="round trip")
    latency_axis.set_ylabel("ms")
    latency_axis.set_xlabel("slot")
    latency_axis.legend(loc="upper left", fontsize="small")
    fleet_axis = latency_axis.twinx()
    fleet_axis.step(slots, [r.servers for r in result.records], where="post", color="tab:olive", label="drones")
    fleet_axis.set_ylabel("drones")
    fleet_axis.legend(loc="upper right", fontsize="small")
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=100)
    plt.close(figure)
