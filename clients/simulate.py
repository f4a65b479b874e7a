"""An edge controller driving the service over a dynamic MEC cell (``lognn simulate``).

The cell is a square area served by hovering drones. Users move by random waypoint;
drones arrive and depart (at least one always stays); every slot each user has a new task;
channel gains follow distance path loss with log-normal shadowing,
``h = g0 (d0 / dist)^alpha 10^(X / 10)`` with ``X ~ N(0, sigma_dB^2)``, in real units
(bits, cycles/s, watts, a thermal noise floor), so the service's normalisation is exercised.

Every slot the controller calls ``/allocate``; on sampled slots it also asks the
reference solver (``local-search``) for the same scenario and tracks the relative gap.
When the recent gap passes a threshold, or on a schedule, it starts ``/finetune`` on the
service's recent traffic and keeps allocating while the job runs. Only numpy is used here.
"""

from __future__ import annotations

import csv
import math
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Callable

import numpy as np

from clients.client import LognnClient
from clients.errors import Conflict, Overloaded, ValidationError, WaitTimeout
from clients.models import AllocateRequest, FinetuneRequest, Job, Link, Params, Server, User

MAX_STEPS = 100_000


@dataclass(frozen=True)
class CellConfig:
    """Physical set-up of the cell, in SI units."""

    area_m: float = 1000.0
    altitude_m: float = 100.0
    # A drone links the users within this horizontal radius; each user's nearest drone always links.
    coverage_m: float = 450.0
    speed_mps: tuple[float, float] = (1.0, 15.0)
    slot_s: float = 1.0
    ref_gain_db: float = -30.0
    ref_distance_m: float = 1.0
    path_loss_exponent: float = 2.8
    shadowing_db: float = 6.0
    bandwidth_hz: float = 1e6
    # Thermal noise -174 dBm/Hz over 1 MHz plus a 10 dB noise figure: -104 dBm.
    noise_dbm: float = -104.0
    p_max_w: float = 0.2
    cycles_per_bit: float = 1000.0
    task_bits: tuple[float, float] = (0.2e6, 2e6)
    server_cpu_hz: tuple[float, float] = (2e9, 8e9)
    arrival_prob: float = 0.1
    departure_prob: float = 0.03
    max_servers: int = 20

    def __post_init__(self) -> None:
        if not (0 <= self.arrival_prob <= 1 and 0 <= self.departure_prob <= 1):
            raise ValueError("arrival_prob and departure_prob must be probabilities in [0, 1]")
        if self.max_servers < 1:
            raise ValueError("max_servers must be >= 1")

    @property
    def noise_w(self) -> float:
        return 10 ** (self.noise_dbm / 10) / 1000

    @classmethod
    def steady_fleet(cls, servers: int, arrival_prob: float = 0.1, **overrides) -> "CellConfig":
        """Churn balanced so the expected fleet stays near ``servers`` drones (arrivals = departures),
        with room for twice as many."""
        return cls(arrival_prob=arrival_prob, departure_prob=arrival_prob / servers,
                   max_servers=2 * servers, **overrides)

    def params(self) -> Params:
        return Params(bandwidth=self.bandwidth_hz, noise_power=self.noise_w,
                      cycles_per_bit=self.cycles_per_bit, p_max=self.p_max_w)


def path_gain(distance_m: np.ndarray, config: CellConfig, rng: np.random.Generator) -> np.ndarray:
    """Linear channel gain: distance path loss times log-normal shadowing (one draw per entry)."""
    shadowing_db = rng.normal(0.0, config.shadowing_db, size=distance_m.shape) if config.shadowing_db else 0.0
    ratio = config.ref_distance_m / np.maximum(distance_m, config.ref_distance_m)
    return 10 ** (config.ref_gain_db / 10) * ratio ** config.path_loss_exponent * 10 ** (shadowing_db / 10)


class MecCell:
    """Users on random-waypoint paths and a changing set of drones; one :meth:`step` per slot."""

    def __init__(self, num_users: int, num_servers: int, *, config: CellConfig = CellConfig(),
                 seed: int = 0) -> None:
        if num_users < 1 or num_servers < 1:
            raise ValueError("a cell needs at least one user and one server")
        self.config = config
        self.rng = np.random.default_rng(seed)
        self.user_ids = [f"u{i + 1}" for i in range(num_users)]
        self.user_pos = self._points(num_users)
        self.waypoint = self._points(num_users)
        self.speed = self._speeds(num_users)
        self.server_ids: list[str] = []
        self.server_pos = np.empty((0, 2))
        self.server_cpu = np.empty(0)
        self._drones_seen = 0
        for _ in range(num_servers):
            self._arrive()
        self.task_bits = self._tasks()

    @property
    def num_users(self) -> int:
        return len(self.user_ids)

    @property
    def num_servers(self) -> int:
        return len(self.server_ids)

    def _points(self, count: int) -> np.ndarray:
        return self.rng.uniform(0.0, self.config.area_m, size=(count, 2))

    def _speeds(self, count: int) -> np.ndarray:
        return self.rng.uniform(*self.config.speed_mps, size=count)

    def _tasks(self) -> np.ndarray:
        return self.rng.uniform(*self.config.task_bits, size=self.num_users)

    def _arrive(self) -> None:
        self._drones_seen += 1
        self.server_ids.append(f"s{self._drones_seen}")
        self.server_pos = np.vstack([self.server_pos, self._points(1)])
        self.server_cpu = np.append(self.server_cpu, self.rng.uniform(*self.config.server_cpu_hz))

    def move_users(self) -> None:
        """Random waypoint: walk towards the waypoint; on reaching it, draw a new one and a new speed."""
        offset = self.waypoint - self.user_pos
        distance = np.linalg.norm(offset, axis=1)
        stride = self.speed * self.config.slot_s
        arrived = distance <= stride
        walking = ~arrived
        self.user_pos[walking] += offset[walking] * (stride[walking] / distance[walking])[:, None]
        self.user_pos[arrived] = self.waypoint[arrived]
        count = int(arrived.sum())
        self.waypoint[arrived] = self._points(count)
        self.speed[arrived] = self._speeds(count)

    def churn_servers(self) -> tuple[list[str], list[str]]:
        """Drones depart with ``departure_prob`` each (never the last one) and one may arrive."""
        leaving = self.rng.random(self.num_servers) < self.config.departure_prob
        if leaving.all():
            leaving[self.rng.integers(self.num_servers)] = False
        departed = [sid for sid, gone in zip(self.server_ids, leaving) if gone]
        keep = ~leaving
        self.server_ids = [sid for sid, stay in zip(self.server_ids, keep) if stay]
        self.server_pos, self.server_cpu = self.server_pos[keep], self.server_cpu[keep]
        arrived = []
        if self.num_servers < self.config.max_servers and self.rng.random() < self.config.arrival_prob:
            self._arrive()
            arrived.append(self.server_ids[-1])
        return arrived, departed

    def step(self) -> None:
        """Advance one slot: movement, drone churn and a fresh task for every user."""
        self.move_users()
        self.churn_servers()
        self.task_bits = self._tasks()

    def gains(self) -> np.ndarray:
        """[N, M] linear gains; 0 where a user is out of a drone's coverage (nearest drone excepted)."""
        horizontal = np.linalg.norm(self.user_pos[:, None, :] - self.server_pos[None, :, :], axis=2)
        distance = np.hypot(horizontal, self.config.altitude_m)
        gain = path_gain(distance, self.config, self.rng)
        covered = horizontal <= self.config.coverage_m
        covered[np.arange(self.num_users), horizontal.argmin(axis=1)] = True
        return np.where(covered, gain, 0.0)

    def request(self, solver: str | None = None) -> AllocateRequest:
        """This slot's scenario as a sparse-links ``/allocate`` body."""
        gain = self.gains()
        users, servers = np.nonzero(gain)
        return AllocateRequest(
            users=[User(id=uid, task_size=float(d)) for uid, d in zip(self.user_ids, self.task_bits)],
            servers=[Server(id=sid, cpu=float(f)) for sid, f in zip(self.server_ids, self.server_cpu)],
            links=[Link(user=self.user_ids[i], server=self.server_ids[j], gain=float(gain[i, j]))
                   for i, j in zip(users, servers)],
            params=self.config.params(), solver=solver)


def uniform_scenario(num_users: int, num_servers: int, seed: int = 0) -> AllocateRequest:
    """A paper-distribution scenario: task sizes, CPUs and dense gains all ~ U(0, 1)."""
    rng = np.random.default_rng(seed)
    # 1 - U[0, 1) lies in (0, 1], so no task, CPU or gain is exactly zero.
    task, cpu = 1 - rng.random(num_users), 1 - rng.random(num_servers)
    gain = 1 - rng.random((num_users, num_servers))
    return AllocateRequest(users=[User(id=f"u{i + 1}", task_size=float(d)) for i, d in enumerate(task)],
                           servers=[Server(id=f"s{j + 1}", cpu=float(f)) for j, f in enumerate(cpu)],
                           channel_gains=gain.tolist())


@dataclass(frozen=True)
class ControllerConfig:
    """How the controller samples comparisons and when it fine-tunes; every loop is bounded."""

    steps: int = 50
    solver: str = "lognn"
    reference_solver: str = "local-search"
    compare_every: int = 5
    gap_threshold: float = 0.10
    gap_window: int = 3
    finetune_every: int = 0
    finetune_steps: int = 50
    max_finetunes: int = 3
    cooldown: int = 5
    final_wait_s: float = 120.0
    poll_interval_s: float = 0.5
    slot_interval_s: float = 0.0

    def __post_init__(self) -> None:
        if not 1 <= self.steps <= MAX_STEPS:
            raise ValueError(f"steps must be within 1..{MAX_STEPS}")
        if min(self.compare_every, self.finetune_every, self.max_finetunes, self.cooldown) < 0 or self.gap_window < 1:
            raise ValueError("compare_every, finetune_every, max_finetunes, cooldown must be >= 0, gap_window >= 1")


@dataclass
class SlotRecord:
    """One row of the CSV."""

    slot: int
    users: int
    servers: int
    links: int
    delay_mean: float
    delay_max: float
    reference_delay: float
    gap: float
    inference_ms: float
    round_trip_ms: float
    model_version: str
    solver: str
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


@dataclass
class SimulationResult:
    records: list[SlotRecord] = field(default_factory=list)
    finetunes: list[FinetuneEvent] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    final_model_version: str | None = None

    def summary(self) -> dict[str, object]:
        delays = [r.delay_mean for r in self.records]
        gaps = [r.gap for r in self.records if not math.isnan(r.gap)]
        return {
            "slots": len(self.records),
            "median_delay": float(np.median(delays)) if delays else math.nan,
            "median_inference_ms": float(np.median([r.inference_ms for r in self.records])) if delays else math.nan,
            "mean_gap": float(np.mean(gaps)) if gaps else math.nan,
            "finetunes": [f"{e.job_id}:{e.status}" for e in self.finetunes],
            "final_model_version": self.final_model_version,
        }


class EdgeController:
    """The controller loop: allocate every slot, compare on samples, fine-tune when it pays."""

    def __init__(self, client: LognnClient, cell: MecCell, config: ControllerConfig,
                 on_slot: Callable[[SlotRecord], None] | None = None,
                 on_note: Callable[[str], None] | None = None) -> None:
        self.client, self.cell, self.config = client, cell, config
        self.on_slot, self.on_note = on_slot, on_note
        self.result = SimulationResult()
        self._gaps: list[float] = []
        self._job: FinetuneEvent | None = None
        self._last_job_end = -math.inf
        self._compare = config.compare_every > 0
        self._finetune = True

    def run(self) -> SimulationResult:
        for slot in range(self.config.steps):
            if slot:
                self.cell.step()
                if self.config.slot_interval_s:
                    time.sleep(self.config.slot_interval_s)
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
        started = time.perf_counter()
        answer = self.client.allocate(request, solver=self.config.solver)
        round_trip_ms = (time.perf_counter() - started) * 1000
        record = SlotRecord(slot=slot, users=len(request.users), servers=len(request.servers),
                            links=len(request.links or []), delay_mean=answer.predicted_delay.mean,
                            delay_max=answer.predicted_delay.max, reference_delay=math.nan, gap=math.nan,
                            inference_ms=answer.inference_ms, round_trip_ms=round_trip_ms,
                            model_version=answer.model_version or "none", solver=answer.solver)
        if self._compare and slot % self.config.compare_every == 0:
            self._compare_with_reference(request, record)
        return record

    def _compare_with_reference(self, request: AllocateRequest, record: SlotRecord) -> None:
        try:
            reference = self.client.allocate(request, solver=self.config.reference_solver)
        except ValidationError as error:
            self._compare = False
            self._note(f"comparison off: the service refused solver {self.config.reference_solver!r} ({error.message})")
            return
        record.reference_delay = reference.predicted_delay.mean
        record.gap = record.delay_mean / record.reference_delay - 1
        self._gaps = (self._gaps + [record.gap])[-self.config.gap_window:]

    def _trigger_reason(self, slot: int) -> str | None:
        config = self.config
        if not self._finetune or self._job is not None or len(self.result.finetunes) >= config.max_finetunes:
            return None
        if slot - self._last_job_end <= config.cooldown:
            return None
        if config.finetune_every and slot > 0 and slot % config.finetune_every == 0:
            return "schedule"
        if len(self._gaps) == config.gap_window:
            recent = float(np.mean(self._gaps))
            if recent > config.gap_threshold:
                return f"gap {recent:.1%} > {config.gap_threshold:.1%}"
        return None

    def _maybe_finetune(self, slot: int, record: SlotRecord) -> None:
        reason = self._trigger_reason(slot)
        if reason is None:
            return
        try:
            accepted = self.client.finetune(FinetuneRequest(use_recent_traffic=True, steps=self.config.finetune_steps))
        except (Conflict, Overloaded) as error:
            self._last_job_end = slot
            self._note(f"slot {slot}: fine-tune not started, retrying after the cooldown ({error.message})")
            return
        except ValidationError as error:
            self._finetune = False
            self._note(f"slot {slot}: fine-tuning off, the service refused the request ({error.message})")
            return
        self._job = FinetuneEvent(job_id=accepted.job_id, reason=reason, start_slot=slot)
        self.result.finetunes.append(self._job)
        record.event = _join(record.event, f"finetune {accepted.job_id} started ({reason})")

    def _poll_job(self, slot: int, record: SlotRecord) -> None:
        if self._job is not None:
            self._settle(self.client.get_job(self._job.job_id), slot, record)

    def _settle(self, job: Job, slot: int, record: SlotRecord) -> None:
        event = self._job
        event.status = job.status
        if not job.finished:
            return
        event.end_slot = slot
        event.validation_active, event.validation_candidate = job.validation.active, job.validation.candidate
        event.model_version = job.model_version
        outcome = f" -> version {job.model_version}" if job.status == "succeeded" else ""
        record.event = _join(record.event, f"finetune {job.job_id} {job.status}{outcome}")
        self._job, self._last_job_end, self._gaps = None, slot, []

    def _finish_job(self) -> None:
        """Bounded wait for a job still running when the slots run out, so its outcome is reported.

        The outcome is written on the last slot's record and announced as a note.
        """
        if self._job is None:
            return
        try:
            job = self.client.wait_for_job(self._job.job_id, poll_interval=self.config.poll_interval_s,
                                           timeout=self.config.final_wait_s)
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


def plot(result: SimulationResult, path: Path) -> None:
    """Delay over time (with reference-solver samples) above inference latency; fine-tunes marked."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    slots = [r.slot for r in result.records]
    figure, (delay_axis, latency_axis) = plt.subplots(2, 1, sharex=True, figsize=(10, 6),
                                                      gridspec_kw={"height_ratios": [3, 1]})
    delay_axis.plot(slots, [r.delay_mean for r in result.records], label="service mean delay", color="tab:blue")
    sampled = [r for r in result.records if not math.isnan(r.reference_delay)]
    if sampled:
        delay_axis.scatter([r.slot for r in sampled], [r.reference_delay for r in sampled], marker="x",
                           color="black", label="local-search (sampled)", zorder=3)
    for event in result.finetunes:
        delay_axis.axvline(event.start_slot, color="grey", linestyle="--", linewidth=1)
        if event.finished:
            delay_axis.axvline(event.end_slot, color=OUTCOME_COLOURS.get(event.status, "tab:red"), linewidth=1.5,
                               label=f"finetune {event.job_id} {event.status}")
    delay_axis.set_ylabel("mean delay per user (s)")
    delay_axis.set_title("Edge controller over a dynamic MEC cell (dashed: fine-tune started)")
    delay_axis.legend(loc="upper right", fontsize="small")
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
