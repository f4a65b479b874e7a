"""``lognn bench torchrun``: one training config, trained by 1 process and by K under torchrun.

Each run is ``lognn train`` in subprocesses, exactly as an operator starts it: ``python -m
service.cli train`` for one process, ``python -m torch.distributed.run --standalone
--nproc-per-node=K -m service.cli train`` for K. Every run sees the same number of cells in
all (docs/OPERATIONS.md, "Training under torchrun"):

- the single-process baseline: ``--steps`` steps of the config's batch, one torch thread (on
  this shared 2-core VM a second intra-op thread made training about 7 times slower,
  docs/BENCHMARKS.md; ``--all-cores-baseline`` adds a run with a thread per core, and the
  verdicts take the faster baseline);
- K processes, batch "split": the same steps, each step's batch divided between the ranks
  (the same learning-rate schedule, step for step);
- K processes, batch "per-rank": ``--steps / K`` steps, each rank a whole batch;
- with ``--spread-seed S``, the baseline again with seed S: how far one process lands from
  itself, which says what a held-out ratio between two runs can show at all.

The K-process runs use ``cores / K`` threads each. For each run: the wall time of the whole
command (start-up and validation included) and of ``fit`` alone, and the exact mean delay of
its best model (default pipeline, no safety floor) on one fixed test set of paper cells that
no run trains or selects on.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, NotRequired, TypedDict

import torch

import service
from benchmarks.harness import add_results_option, write_results
from service.core.data import reference_set
from service.core.evaluation import model_mean_delay
from service.core.model import LOGNN, LOGNNConfig
from service.core.training.distributed import World, threads_per_process
from service.infra.storage import model_from_checkpoint


class BenchConfig(TypedDict):
    """The training config file the runs read (``model``: :class:`LOGNNConfig` fields, absent for the defaults)."""

    learning_rate: float
    batch_size: int
    target_links: int
    held_out: int
    families: dict[str, float]
    seed: int
    model: NotRequired[dict[str, Any]]


# The small config the runs share: paper cells only (one unit system, so mean delays are
# comparable), about 2000 links in at most 16 cells per step; steps come from --steps.
BENCH_CONFIG: BenchConfig = {
    "learning_rate": 1e-3,
    "batch_size": 16,
    "target_links": 2000,
    "held_out": 4,
    "families": {"paper": 1.0},
    "seed": 0,
}
# The test cells: their own seed, away from the validation cells (HELD_OUT_SEED) and the store's
# reference set, so the model a run selects is scored on cells it never saw.
TEST_SEED = 777
TEST_CELLS = 16
DEFAULT_STEPS = 1200
# The held-out target: the K-process result within this fraction of the single-process one.
TARGET_RATIO = 0.01
# The runs import this very source tree, installed or not.
SOURCE_ROOT = str(Path(service.__file__).resolve().parent.parent)


def cores() -> int:
    return len(os.sched_getaffinity(0))


@dataclass(frozen=True)
class RunSpec:
    """One training run of the benchmark: who trains, with which threads, how many steps."""

    name: str
    processes: int
    threads: int
    steps: int
    batch: str = "split"  # TrainConfig.data_parallel_batch
    seed: int | None = None  # None: the config's

    def command(self, config_path: Path, out: Path) -> list[str]:
        """The ``lognn train`` command line of this run."""
        train = ["-m", "service.cli", "train", "--config", str(config_path), "--out", str(out)]
        train += [
            "--threads",
            str(self.threads),
            "--steps",
            str(self.steps),
            "--eval-every",
            str(eval_every(self.steps)),
        ]
        train += ["--data-parallel-batch", self.batch]
        if self.seed is not None:
            train += ["--seed", str(self.seed)]
        if self.processes == 1:
            return [sys.executable, *train]
        launcher = ["-m", "torch.distributed.run", "--standalone", f"--nproc-per-node={self.processes}"]
        return [sys.executable, *launcher, *train]


def eval_every(steps: int) -> int:
    """Three evaluations per run, the last at the end."""
    return max(1, steps // 3)


def run_once(spec: RunSpec, config_path: Path, work: Path, test_cells: list) -> dict:
    """Train one run in subprocesses; its timings and its best model's mean delay on ``test_cells``."""
    out = work / spec.name
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [SOURCE_ROOT, os.environ.get("PYTHONPATH")])))
    env.setdefault("GLOO_SOCKET_IFNAME", "lo")  # the ranks talk over loopback only
    print(f"{spec.name}: {spec.processes} process(es) x {spec.threads} thread(s)", file=sys.stderr, flush=True)
    load_before = os.getloadavg()[0]
    started = time.monotonic()
    completed = subprocess.run(
        spec.command(config_path, out),
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
        check=True,
    )
    wall = time.monotonic() - started
    summary = json.loads(completed.stdout.strip().splitlines()[-1])
    model = model_from_checkpoint(out / "best.pt").eval()
    return {
        **asdict(spec),
        "wall_s": round(wall, 1),
        "fit_s": summary["wall_s"],  # fit() alone, its evaluations included
        "best_step": summary["best"]["step"],
        "test_mean_delay": model_mean_delay(model, test_cells),
        "load_1min": [round(load_before, 2), round(os.getloadavg()[0], 2)],
    }


def _time_all_reduce(rank: int, size: int, init_file: str, numel: int, rounds: int, out: str) -> None:
    """One rank of :func:`all_reduce_ms`; rank 0 writes the per-round seconds to ``out``."""
    import torch.distributed as dist

    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=size)
    try:
        gradient = torch.ones(numel)
        for _ in range(10):  # connections up, buffers allocated
            dist.all_reduce(gradient)
        seconds = []
        for _ in range(rounds):
            started = time.perf_counter()
            dist.all_reduce(gradient)
            seconds.append(time.perf_counter() - started)
        if rank == 0:
            Path(out).write_text(json.dumps(seconds))
    finally:
        dist.destroy_process_group()


def all_reduce_ms(processes: int, numel: int, rounds: int = 300) -> dict:
    """Median and 90th percentile milliseconds of one gloo all-reduce of ``numel`` float32
    (the model's gradient) between ``processes`` processes on this machine."""
    import torch.multiprocessing as mp

    with tempfile.TemporaryDirectory(prefix="lognn-allreduce-") as scratch:
        out = Path(scratch) / "seconds.json"
        args = (processes, str(Path(scratch) / "init"), numel, rounds, str(out))
        mp.spawn(_time_all_reduce, args=args, nprocs=processes, join=True)
        seconds = sorted(json.loads(out.read_text()))
    return {
        "floats": numel,
        "median_ms": round(1e3 * seconds[len(seconds) // 2], 3),
        "p90_ms": round(1e3 * seconds[int(0.9 * len(seconds))], 3),
    }


def plan(
    processes: int, steps: int, all_cores_baseline: bool, spread_seed: int | None = None
) -> tuple[list[RunSpec], list[RunSpec]]:
    """(single-process baselines, compared runs). Every run sees the same cells in all:
    "split" takes the baseline's steps, each a K-way split batch; "per-rank" takes K times
    fewer steps of K whole batches. ``spread_seed`` adds the baseline again with another seed:
    how far one process lands from itself, the noise floor of the held-out ratio."""
    baselines = [RunSpec("1-process", 1, 1, steps)]
    if all_cores_baseline and cores() > 1:
        baselines.append(RunSpec("1-process-all-cores", 1, cores(), steps))
    threads = threads_per_process(cores(), World(0, processes))
    compared = [
        RunSpec(f"{processes}-process-split", processes, threads, steps, "split"),
        RunSpec(f"{processes}-process-per-rank", processes, threads, max(1, steps // processes), "per-rank"),
    ]
    if spread_seed is not None:
        compared.append(RunSpec(f"1-process-seed-{spread_seed}", 1, 1, steps, seed=spread_seed))
    return baselines, compared


def verdict(run: dict, baseline: dict) -> dict:
    ratio = run["test_mean_delay"] / baseline["test_mean_delay"]
    speedup = baseline["wall_s"] / run["wall_s"]
    return {
        "run": run["name"],
        "processes": run["processes"],
        "held_out_ratio": ratio,
        "speedup_wall": speedup,
        "speedup_fit": baseline["fit_s"] / run["fit_s"],
        "target_met": abs(ratio - 1) <= TARGET_RATIO and speedup > 1,
    }


def run(
    processes: int, steps: int, test_count: int, all_cores_baseline: bool, work: Path, spread_seed: int | None = None
) -> dict:
    config_path = work / "config.json"
    config_path.write_text(json.dumps(BENCH_CONFIG))
    test_cells = reference_set("paper", test_count, seed=TEST_SEED)
    baseline_specs, parallel_specs = plan(processes, steps, all_cores_baseline, spread_seed)
    baselines = [run_once(spec, config_path, work, test_cells) for spec in baseline_specs]
    parallel = [run_once(spec, config_path, work, test_cells) for spec in parallel_specs]
    # The verdict is against the fastest single-process run: no speed-up from a slow baseline.
    baseline = min(baselines, key=lambda entry: entry["wall_s"])
    parameters = sum(p.numel() for p in LOGNN(LOGNNConfig.from_dict(BENCH_CONFIG.get("model", {}))).parameters())
    return {
        "all_reduce": all_reduce_ms(processes, parameters),
        "config": BENCH_CONFIG,
        "steps": steps,
        "cores": cores(),
        "test_cells": test_count,
        "runs": baselines + parallel,
        "baseline": baseline["name"],
        "verdicts": [verdict(entry, baseline) for entry in parallel],
    }


def markdown(result: dict) -> str:
    lines = [
        f"{result['steps']} single-process steps, {result['cores']} cores, "
        f"test set: {result['test_cells']} paper cells (seed {TEST_SEED})",
        "",
        "| run | processes x threads | batch | steps | wall s | fit s | best step | test mean delay "
        "| load (1 min) before, after |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for entry in result["runs"]:
        load = ", ".join(f"{value:.2f}" for value in entry["load_1min"])
        batch = entry["batch"] if entry["processes"] > 1 else "-"
        lines.append(
            f"| {entry['name']} | {entry['processes']} x {entry['threads']} | {batch} | {entry['steps']} "
            f"| {entry['wall_s']} | {entry['fit_s']} | {entry['best_step']} | {entry['test_mean_delay']:.5g} | {load} |"
        )
    reduce = result["all_reduce"]
    lines += [
        "",
        f"One gloo all-reduce of the gradient ({reduce['floats']} floats) between the processes: median "
        f"{reduce['median_ms']} ms, 90th percentile {reduce['p90_ms']} ms; a step of the single-process run: "
        f"{1e3 * result['runs'][0]['fit_s'] / result['runs'][0]['steps']:.1f} ms (fit s / steps, evaluations included).",
        "",
        f"Against {result['baseline']} (target: within {TARGET_RATIO:.0%}, less wall time):",
        "",
    ]
    for entry in result["verdicts"]:
        figures = (
            f"- {entry['run']}: speed-up x{entry['speedup_wall']:.2f} wall, x{entry['speedup_fit']:.2f} fit alone; "
            f"held-out delay ratio {entry['held_out_ratio']:.4f}"
        )
        if entry["processes"] == 1:  # the spread run: no target, it is the noise floor
            lines.append(f"{figures} (one process against itself: the noise floor)")
        else:
            lines.append(f"{figures}: **{'met' if entry['target_met'] else 'missed'}**")
    return "\n".join(lines) + "\n"


def register(kinds: argparse._SubParsersAction) -> None:
    parser = kinds.add_parser(
        "torchrun",
        help="train one small config with 1 process and with K under torchrun: wall time, held-out delay",
    )
    parser.add_argument("--processes", type=int, default=2, help="processes of the torchrun run")
    parser.add_argument("--steps", type=int, default=DEFAULT_STEPS, help="optimiser steps of the single-process run")
    parser.add_argument("--test-cells", type=int, default=TEST_CELLS, help="paper cells every result is scored on")
    parser.add_argument(
        "--all-cores-baseline",
        action="store_true",
        help="also train one process with a thread per core (slow on a loaded VM: docs/BENCHMARKS.md)",
    )
    parser.add_argument(
        "--spread-seed",
        type=int,
        help="also train the single-process run with this seed: the ratio one process gets against itself",
    )
    parser.add_argument("--keep", type=Path, help="keep the run directories here (default: a temporary one)")
    add_results_option(parser, "torchrun")
    parser.set_defaults(handler=run_bench)


def run_bench(args: argparse.Namespace) -> int:
    with tempfile.TemporaryDirectory(prefix="lognn-bench-torchrun-") as scratch:
        work = args.keep or Path(scratch)
        work.mkdir(parents=True, exist_ok=True)
        result = run(args.processes, args.steps, args.test_cells, args.all_cores_baseline, work, args.spread_seed)
    result["date_utc"] = time.strftime("%Y-%m-%d %H:%M", time.gmtime())
    print("## lognn bench torchrun\n\n" + markdown(result))
    write_results(args, result)
    return 0
