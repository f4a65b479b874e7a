"""``lognn bench quality``: the learned allocator's delay and speed, by scenario family.

Part 1, by family. For every scenario family (docs/MODEL.md, "Scenario families") it solves
the family's fixed reference cells with ``lognn`` (the default pipeline and the safety
floor), ``lognn-refine`` (at its 50 ms default budget, or ``--refine-budget``), the floor
alone and ``local-search``, and reports per family:
the mean and the worst-cell ratio of each solver's mean delay to local-search's, the mean
delay itself, each solver's median time, and the time ratio to local-search. ``lognn`` and
``lognn-refine`` score links with the inference engine the service answers with
(``LOGNN_INFERENCE``'s default: the compiled forward pass), so their times are the service's.

Part 2, the paper's draw. For every M of the paper's Table IV, at N = 3M and N = 2M, the
mean delay of each post-processing pipeline (without the floor, to show what each step
buys), of the default ``lognn`` answer and of local-search, beside the paper's LOGNN row.

Part 3, speed: the median time of one scenario at N = 90, M = 30 per pipeline.

Results go to stdout as markdown and to the result file (``benchmarks/results/quality.json``
by default: the figures of :func:`run` and the model they are of); progress goes to stderr.
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import torch

from benchmarks.harness import Entry, add_results_option, run_entry, write_results
from model_store import SHIPPED_ROOT
from service.core.data import FAMILIES, paper_instances, reference_set
from service.core.evaluation import check_batch, measure, model_allocator
from service.core.model import LOGNN
from service.core.postprocess import DEFAULT_PIPELINE, PIPELINES, allocate, floor_allocation
from service.core.problem import Allocation, Scenario, collate, denormalise, normalise
from service.infra.settings import Settings
from service.infra.storage import model_from_checkpoint, open_store
from service.serving.models import inference_engine
from service.solvers.local_search import local_search
from service.solvers.refine import DEFAULT_TIME_BUDGET_S as REFINE_BUDGET_S
from service.solvers.refine import refine

# Paper Table IV, LOGNN row: mean delay per user by M (docs/PAPER.md).
PAPER_LOGNN = {2: 6.48, 3: 7.80, 4: 6.08, 5: 6.39, 6: 7.13, 7: 6.08, 15: 5.15, 20: 5.15, 25: 5.01, 30: 5.17}
FULL_SERVERS = (2, 3, 4, 5, 6, 7, 15, 20, 25, 30)
QUICK_SERVERS = (2, 5, 15, 30)
TIMING_SIZE = (90, 30)
BENCH_SEED = 777
# The reference cells' seed for this bench: not the training validation seed.
FAMILY_SEED = 424242
SOLVERS = ("lognn", "lognn-refine", "floor", "local-search")


def floor_only(scenario: Scenario) -> Allocation:
    """The safety floor's answer alone (best-SNR start, the default pipeline's moves)."""
    canonical, scale = normalise(scenario.as_batch())
    return denormalise(floor_allocation(canonical), scale).scenario(scenario.as_batch(), 0)


def family_solvers(
    model: LOGNN, search_budget_s: float | None, refine_budget_s: float | None
) -> dict[str, Callable[[Scenario, int], Allocation]]:
    engine = inference_engine(model.eval(), Settings().inference)
    network = model_allocator(engine)
    return {
        "lognn": lambda cell, _: network(cell),
        "lognn-refine": lambda cell, _: refine(engine, cell, time_budget_s=refine_budget_s),
        "floor": lambda cell, _: floor_only(cell),
        "local-search": lambda cell, _: local_search(cell, time_budget_s=search_budget_s, seed=0),
    }


def family_row(
    model: LOGNN, family: str, count: int, seed: int, search_budget_s: float | None, refine_budget_s: float | None
) -> dict:
    """One family's figures on its reference cells (see the module docstring)."""
    cells = reference_set(family, count, seed=seed)
    with torch.no_grad():
        entries = {
            name: run_entry(solve, cells, warm_up=True)
            for name, solve in family_solvers(model, search_budget_s, refine_budget_s).items()
        }
    reference = entries["local-search"]
    row: dict = {"family": family, "cells": len(cells), "links": statistics.median(c.num_links for c in cells)}
    for name, entry in entries.items():
        ratios = entry.ratios_to(reference)
        row[name] = {
            "mean_ratio": statistics.fmean(ratios),
            "worst_ratio": max(ratios),
            "mean_delay": entry.mean_delay,
            "median_ms": 1e3 * statistics.median(entry.seconds),
            "time_ratio": statistics.median(entry.seconds) / statistics.median(reference.seconds),
            "infeasible": entry.infeasible,
            "infinite": sum(not math.isfinite(delay) for delay in entry.delays),
        }
    return row


def pipeline_delays(model: LOGNN, scenarios: Sequence[Scenario]) -> dict[str, float]:
    """Mean over ``scenarios`` of the exact mean delay, per pipeline without the floor, and
    of the default answer (``lognn``: the default pipeline with the floor), each pipeline
    allocating all the scenarios as one batch."""
    batch = collate(scenarios)
    delays = {}
    for name, pipeline, floor in [*((p, p, False) for p in PIPELINES), ("lognn", DEFAULT_PIPELINE, True)]:
        measurements = check_batch(batch, allocate(model, batch, pipeline, floor))
        delays[name] = statistics.fmean(measurement.mean_delay for measurement in measurements)
    return delays


def paper_row(model: LOGNN, users: int, servers: int, count: int, seed: int, search_budget_s: float | None) -> dict:
    scenarios = paper_instances(users, servers, count, seed * 1_000_003 + users * 1_000 + servers)
    row: dict = {"users": users, "servers": servers, "instances": count, "paper_lognn": PAPER_LOGNN.get(servers)}
    row.update(pipeline_delays(model, scenarios))
    search: Entry = run_entry(lambda cell, _: local_search(cell, time_budget_s=search_budget_s, seed=0), scenarios)
    row["local-search"] = search.mean_delay
    row["local_search_ms"] = 1e3 * statistics.median(search.seconds)
    return row


def median_ms(model: LOGNN, scenario: Scenario, pipeline: str, floor: bool, repeats: int) -> tuple[float, float]:
    """Median wall and CPU ms of normalise + forward + post-processing of one scenario, 1 thread."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        solve = model_allocator(model, pipeline, floor)
        for _ in range(3):
            solve(scenario)
        measurements = [measure(solve, scenario) for _ in range(repeats)]
    finally:
        torch.set_num_threads(previous)
    wall = statistics.median(measurement.wall_s for measurement in measurements)
    cpu = statistics.median(measurement.cpu_s for measurement in measurements)
    return 1e3 * wall, 1e3 * cpu


def timing_rows(model: LOGNN, repeats: int) -> list[dict]:
    users, servers = TIMING_SIZE
    scenario = paper_instances(users, servers, 1, BENCH_SEED)[0]
    rows = []
    for name, pipeline, floor in [*((p, p, False) for p in PIPELINES), ("lognn", DEFAULT_PIPELINE, True)]:
        wall, cpu = median_ms(model, scenario, pipeline, floor, repeats)
        rows.append({"pipeline": name, "ms_1_thread": wall, "cpu_ms_1_thread": cpu})
    return rows


def _progress(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def run(
    model: LOGNN,
    quick: bool,
    search_budget_s: float | None,
    seed: int = BENCH_SEED,
    families: Sequence[str] = tuple(FAMILIES),
    progress: Callable[[str], None] = _progress,
    refine_budget_s: float | None = REFINE_BUDGET_S,
    paper: bool = True,
) -> dict:
    """Every table of the bench as data (see the module docstring); ``paper=False`` leaves out
    part 2, the paper's draw."""
    model.eval()
    count = 4 if quick else 12
    family_rows = []
    for family in families:
        family_rows.append(family_row(model, family, count, FAMILY_SEED + seed, search_budget_s, refine_budget_s))
        progress(f"  family {family} done")
    tables = {}
    for ratio in (3, 2) if paper else ():
        rows = []
        for servers in QUICK_SERVERS if quick else FULL_SERVERS:
            rows.append(paper_row(model, ratio * servers, servers, 5 if quick else 30, seed, search_budget_s))
            progress(f"  paper N={ratio * servers} M={servers} done")
        tables[f"N={ratio}M"] = rows
    return {
        "families": family_rows,
        "paper": tables,
        "timing": timing_rows(model, 10 if quick else 50),
        "quick": quick,
        "local_search_budget_s": search_budget_s,
        "refine_budget_s": refine_budget_s,
        "load_average": " ".join(f"{value:.2f}" for value in os.getloadavg()),
    }


def quality_summary(model: LOGNN, quick: bool = True, search_budget_s: float = 0.3) -> dict:
    """The figures a model store manifest records about a model (see docs/BENCHMARKS.md)."""
    result = run(model, quick, search_budget_s, progress=lambda message: None)
    summary: dict = {"quick": quick, "pipeline": DEFAULT_PIPELINE, "families": {}}
    for row in result["families"]:
        summary["families"][row["family"]] = {name: round(row[name]["mean_ratio"], 4) for name in SOLVERS}
    lognn = next(row for row in result["timing"] if row["pipeline"] == "lognn")
    summary["ms_90x30_1_thread"] = round(lognn["ms_1_thread"], 3)
    return summary


def _number(value: float | None) -> str:
    if value is None:
        return "-"
    if not math.isfinite(value):
        return "inf"
    return f"{value:.3g}" if abs(value) < 1e4 else f"{value:.3e}"


def family_markdown(rows: list[dict]) -> str:
    lines = [
        "### By family: ratio of mean delay to local-search (mean / worst cell), and median time",
        "",
        "| family | cells | median links | "
        + " | ".join(f"{name} ratio" for name in SOLVERS[:-1])
        + " | local-search mean delay | "
        + " | ".join(f"{name} ms" for name in SOLVERS)
        + " | lognn time / local-search | lognn-refine time / local-search |",
        "|" + "---|" * (5 + 2 * len(SOLVERS)),
    ]
    for row in rows:
        ratios = [f"{row[name]['mean_ratio']:.3f} / {_number(row[name]['worst_ratio'])}" for name in SOLVERS[:-1]]
        times = [f"{row[name]['median_ms']:.1f}" for name in SOLVERS]
        lines.append(
            f"| {row['family']} | {row['cells']} | {row['links']:.0f} | "
            + " | ".join(ratios)
            + f" | {_number(row['local-search']['mean_delay'])} | "
            + " | ".join(times)
            + f" | {row['lognn']['time_ratio']:.3f} | {row['lognn-refine']['time_ratio']:.3f} |"
        )
    worst = max(row["lognn"]["worst_ratio"] for row in rows)
    means = [row["lognn"]["mean_ratio"] for row in rows]
    infeasible = sum(row[name]["infeasible"] for row in rows for name in SOLVERS)
    infinite = sum(row[name]["infinite"] for row in rows for name in SOLVERS)
    lines += [
        "",
        f"lognn / local-search: mean ratio per family {min(means):.3f}..{max(means):.3f}, "
        f"worst cell {worst:.3f}; infeasible answers {infeasible}, infinite delays {infinite}.",
    ]
    return "\n".join(lines) + "\n"


def paper_markdown(tables: dict) -> str:
    names = [*PIPELINES, "lognn", "local-search"]
    lines = []
    for title, rows in tables.items():
        lines += [
            f"### Paper draw, mean delay per user, {title} (pipelines without the floor)",
            "",
            "| M | N | paper LOGNN | " + " | ".join(names) + " | lognn / local-search | local-search ms |",
            "|" + "---|" * (len(names) + 5),
        ]
        for row in rows:
            cells = [_number(row[name]) for name in names]
            lines.append(
                f"| {row['servers']} | {row['users']} | {_number(row['paper_lognn'])} | "
                + " | ".join(cells)
                + f" | {row['lognn'] / row['local-search']:.3f} | "
                f"{row['local_search_ms']:.1f} |"
            )
        ratios = [row["lognn"] / row["local-search"] for row in rows]
        lines += ["", f"lognn / local-search: mean {statistics.fmean(ratios):.3f}, worst {max(ratios):.3f}", ""]
    return "\n".join(lines)


def markdown(result: dict) -> str:
    users, servers = TIMING_SIZE
    lines = [
        family_markdown(result["families"]),
        paper_markdown(result["paper"]),
        f"### Median time of one scenario (normalise + forward + post-processing), N={users}, M={servers}, 1 thread",
        "",
        "| pipeline | wall ms | CPU ms |",
        "|---|---|---|",
    ]
    lines += [
        f"| {row['pipeline']} | {row['ms_1_thread']:.2f} | {row['cpu_ms_1_thread']:.2f} |" for row in result["timing"]
    ]
    lines += ["", f"load average while timing: {result['load_average']}"]
    return "\n".join(lines) + "\n"


def register(kinds: argparse._SubParsersAction) -> None:
    parser = kinds.add_parser(
        "quality",
        help="delay of the learned allocator by scenario family, beside local search and the paper",
    )
    parser.add_argument("--quick", action="store_true", help="4 cells per family and 4 paper sizes, 5 instances each")
    parser.add_argument("--model-store", type=Path, help="model store directory (default: the shipped one)")
    parser.add_argument("--version", help="model version (default: the active one)")
    parser.add_argument("--checkpoint", type=Path, help="a training run's best.pt instead of a store version")
    parser.add_argument("--families", nargs="+", default=list(FAMILIES), choices=list(FAMILIES), help="families to run")
    parser.add_argument(
        "--local-search-budget",
        type=budget_seconds,
        default=0.3,
        help="time budget per instance of the local-search reference, in seconds ('none': until a local "
        "optimum, a reference that does not depend on the machine's load)",
    )
    parser.add_argument(
        "--refine-budget",
        type=budget_seconds,
        default=REFINE_BUDGET_S,
        help="time budget per cell of lognn-refine, in seconds ('none': search until a local optimum)",
    )
    parser.add_argument("--seed", type=int, default=BENCH_SEED, help="instance seed")
    parser.add_argument("--skip-paper", action="store_true", help="leave out part 2, the paper's draw by M")
    parser.add_argument("--out", type=Path, help="also write the markdown tables to this file")
    add_results_option(parser, "quality")
    parser.set_defaults(handler=run_quality)


def budget_seconds(text: str) -> float | None:
    """A budget argument: positive seconds, or ``none`` for no budget."""
    if text.lower() == "none":
        return None
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"a budget must be positive seconds or 'none', got {text!r}")
    return value


def _budget(seconds: float | None) -> str:
    return "none" if seconds is None else f"{seconds} s"


def load_model(args: argparse.Namespace) -> tuple[LOGNN, str]:
    """The model a bench command names: a training checkpoint, a store version or the active one."""
    if args.checkpoint is not None:
        return model_from_checkpoint(args.checkpoint).eval(), f"checkpoint {args.checkpoint}"
    store = open_store(args.model_store or SHIPPED_ROOT)
    loaded = store.load(args.version) if args.version else store.active()
    if not isinstance(loaded.model, LOGNN):
        raise TypeError(f"model version {loaded.version} is not a LOGNN")
    return loaded.model.eval(), f"model version {loaded.version}"


def run_quality(args: argparse.Namespace) -> int:
    model, source = load_model(args)
    started = time.perf_counter()
    load_before = " ".join(f"{value:.2f}" for value in os.getloadavg())
    result = run(
        model,
        args.quick,
        args.local_search_budget,
        args.seed,
        args.families,
        refine_budget_s=args.refine_budget,
        paper=not args.skip_paper,
    )
    text = (
        f"## lognn bench quality{' --quick' if args.quick else ''} ({source}, default pipeline "
        f"{DEFAULT_PIPELINE}, local-search budget {_budget(args.local_search_budget)}, lognn-refine budget "
        f"{_budget(args.refine_budget)})\n\n"
        + markdown(result)
        + f"\nwall time {time.perf_counter() - started:.0f} s; load average at the start {load_before}\n"
    )
    print(text)
    if args.out is not None:
        args.out.write_text(text)
    write_results(args, {"model": source, **result})
    return 0
