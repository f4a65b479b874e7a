"""``lognn bench torchrun``: one training config, trained by 1 process and by K under torchrun.

Each run is ``lognn train`` in subprocesses, exactly as an operator starts it: ``python -m
service.cli train`` for one process, ``python -m torch.distributed.run --standalone
--nproc-per-node=K -m service.cli train`` for K. The runs share the config, so they take the
same number of optimiser steps on the same global batch (K processes split each step's
cells, docs/OPERATIONS.md "Training under torchrun"): equal steps, equal cells seen, equal
learning-rate schedule. Torch threads: ``cores / processes`` each, so every run may use the
whole machine; a second single-process run with one thread shows what the threads alone give.

For each run: the wall time of the whole command (start-up and validation included) and
of ``fit`` alone, and the exact mean delay of its best model (default pipeline, no safety
floor) on one fixed test set of paper cells that no run trains or selects on. The verdict
compares the K-process run against the single-process run on all cores.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import service
from service.core.data import reference_set
from service.core.evaluation import model_mean_delay
from service.storage import model_from_checkpoint

# The small config the runs share: paper cells only (one unit system, so mean delays are
# comparable), about 2000 links in at most 16 cells per step.
BENCH_CONFIG = {
    "steps": 300,
    "learning_rate": 1e-3,
    "batch_size": 16,
    "target_links": 2000,
    "eval_every": 100,
    "held_out": 2,
    "families": {"paper": 1.0},
    "seed": 0,
}
# The test cells: their own seed, away from the validation cells (HELD_OUT_SEED) and the store's
# reference set, so the model a run selects is scored on cells it never saw.
TEST_SEED = 777
TEST_CELLS = 16
# The held-out target: the K-process result within this fraction of the single-process one.
TARGET_RATIO = 0.01
# The runs import this very source tree, installed or not.
SOURCE_ROOT = str(Path(service.__file__).resolve().parent.parent)


def cores() -> int:
    return len(os.sched_getaffinity(0))


def train_command(processes: int, config_path: Path, out: Path, threads: int) -> list[str]:
    """The ``lognn train`` command line of one run."""
    train = ["-m", "service.cli", "train", "--config", str(config_path), "--out", str(out), "--threads", str(threads)]
    if processes == 1:
        return [sys.executable, *train]
    launcher = ["-m", "torch.distributed.run", "--standalone", f"--nproc-per-node={processes}"]
    return [sys.executable, *launcher, *train]


def run_once(name: str, processes: int, threads: int, config_path: Path, work: Path, test_cells: list) -> dict:
    """Train one run in subprocesses; its timings and its best model's mean delay on ``test_cells``."""
    out = work / name
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [SOURCE_ROOT, os.environ.get("PYTHONPATH")])))
    env.setdefault("GLOO_SOCKET_IFNAME", "lo")  # the ranks talk over loopback only
    print(f"{name}: {processes} process(es) x {threads} thread(s)", file=sys.stderr, flush=True)
    load_before = os.getloadavg()[0]
    started = time.monotonic()
    completed = subprocess.run(
        train_command(processes, config_path, out, threads),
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
        "name": name,
        "processes": processes,
        "threads": threads,
        "wall_s": round(wall, 1),
        "fit_s": summary["best"]["elapsed_s"],
        "best_step": summary["best"]["step"],
        "test_mean_delay": model_mean_delay(model, test_cells),
        "load_1min": [round(load_before, 2), round(os.getloadavg()[0], 2)],
    }


def run(processes: int, steps: int, test_count: int, single_thread: bool, work: Path) -> dict:
    config = dict(BENCH_CONFIG, steps=steps, eval_every=max(1, steps // 3))
    config_path = work / "config.json"
    config_path.write_text(json.dumps(config))
    test_cells = reference_set("paper", test_count, seed=TEST_SEED)
    runs = [run_once("1-process", 1, cores(), config_path, work, test_cells)]
    if single_thread and cores() > 1:
        runs.append(run_once("1-process-1-thread", 1, 1, config_path, work, test_cells))
    runs.append(
        run_once(f"{processes}-process", processes, max(1, cores() // processes), config_path, work, test_cells)
    )
    baseline, parallel = runs[0], runs[-1]
    ratio = parallel["test_mean_delay"] / baseline["test_mean_delay"]
    speedup = baseline["wall_s"] / parallel["wall_s"]
    return {
        "config": config,
        "cores": cores(),
        "test_cells": test_count,
        "runs": runs,
        "held_out_ratio": ratio,
        "speedup_wall": speedup,
        "speedup_fit": baseline["fit_s"] / parallel["fit_s"],
        "target_met": abs(ratio - 1) <= TARGET_RATIO and speedup > 1,
    }


def markdown(result: dict) -> str:
    lines = [
        f"{result['config']['steps']} steps, {result['cores']} cores, "
        f"test set: {result['test_cells']} paper cells (seed {TEST_SEED})",
        "",
        "| run | processes x threads | wall s | fit s | best step | test mean delay | load (1 min) before, after |",
        "|---|---|---|---|---|---|---|",
    ]
    for entry in result["runs"]:
        load = ", ".join(f"{value:.2f}" for value in entry["load_1min"])
        lines.append(
            f"| {entry['name']} | {entry['processes']} x {entry['threads']} | {entry['wall_s']} | {entry['fit_s']} "
            f"| {entry['best_step']} | {entry['test_mean_delay']:.5g} | {load} |"
        )
    verdict = "met" if result["target_met"] else "missed"
    lines += [
        "",
        f"Speed-up (wall): x{result['speedup_wall']:.2f}, (fit alone): x{result['speedup_fit']:.2f}; "
        f"held-out delay ratio: {result['held_out_ratio']:.4f}. "
        f"Target (within {TARGET_RATIO:.0%}, less wall time): **{verdict}**.",
    ]
    return "\n".join(lines) + "\n"


def register(kinds: argparse._SubParsersAction) -> None:
    parser = kinds.add_parser(
        "torchrun",
        help="train one small config with 1 process and with K under torchrun: wall time, held-out delay",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument("--processes", type=int, default=2, help="processes of the torchrun run")
    parser.add_argument("--steps", type=int, default=BENCH_CONFIG["steps"], help="optimiser steps of every run")
    parser.add_argument("--test-cells", type=int, default=TEST_CELLS, help="paper cells every result is scored on")
    parser.add_argument(
        "--no-single-thread", action="store_true", help="skip the single-process run with one torch thread"
    )
    parser.add_argument("--keep", type=Path, help="keep the run directories here (default: a temporary one)")
    parser.add_argument("--json-out", type=Path, help="also write the results as JSON")
    parser.set_defaults(handler=run_bench)


def run_bench(args: argparse.Namespace) -> int:
    with tempfile.TemporaryDirectory(prefix="lognn-bench-torchrun-") as scratch:
        work = args.keep or Path(scratch)
        work.mkdir(parents=True, exist_ok=True)
        result = run(args.processes, args.steps, args.test_cells, not args.no_single_thread, work)
    result["date_utc"] = time.strftime("%Y-%m-%d %H:%M", time.gmtime())
    print("## lognn bench torchrun\n\n" + markdown(result))
    if args.json_out is not None:
        args.json_out.write_text(json.dumps(result, indent=1))
    return 0
