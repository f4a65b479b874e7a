"""``lognn bench quality``: the learned allocator's delay and speed on fresh paper instances.

For every size it reports the mean delay per user (averaged over the instances) of each
post-processing pipeline on one forward pass, beside the paper's Table IV LOGNN row (SPEC
section 2), the equal-split allocation and, as the reference, the ``local-search``
solver. A second table gives the median wall time of one scenario's forward pass plus
feasible output at N = 90, M = 30, single-threaded and with the default threads.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from collections.abc import Sequence
from pathlib import Path

import torch

from model_store import DEFAULT_ROOT
from service.bench.harness import run_entry
from service.core.data import paper_instances
from service.core.model import LOGNN
from service.core.postprocess import DEFAULT_PIPELINE, PIPELINES, allocate
from service.core.problem import Scenario, collate, evaluate
from service.solvers.equal_split import equal_split_allocation
from service.solvers.local_search import local_search
from service.storage import model_from_checkpoint, open_store

# Paper Table IV, LOGNN row: mean delay per user by M (SPEC section 2).
PAPER_LOGNN = {2: 6.48, 3: 7.80, 4: 6.08, 5: 6.39, 6: 7.13, 7: 6.08, 15: 5.15, 20: 5.15, 25: 5.01, 30: 5.17}
FULL_SERVERS = tuple(range(2, 8)) + tuple(range(15, 21)) + tuple(range(25, 31))
QUICK_SERVERS = (2, 5, 15, 30)
GENERALISATION = (180, 60)
TIMING_SIZE = (90, 30)
BENCH_SEED = 777


def pipeline_delays(model: LOGNN, scenarios: Sequence[Scenario]) -> dict[str, float]:
    """Mean over ``scenarios`` (all one size) of the exact mean delay, per pipeline."""
    batch = collate(scenarios)
    delays = {}
    for pipeline in PIPELINES:
        allocation = allocate(model, batch, pipeline)
        values = [evaluate(s, allocation.scenario(batch, i)).mean for i, s in enumerate(scenarios)]
        delays[pipeline] = statistics.mean(values)
    return delays


def reference_delays(scenarios: Sequence[Scenario], local_search_budget_s: float | None) -> dict[str, float]:
    equal = run_entry(lambda scenario, seed: equal_split_allocation(scenario), scenarios)
    rows = {"equal-split": statistics.mean(equal.delays)}
    if local_search_budget_s is not None:
        search = run_entry(
            lambda scenario, seed: local_search(scenario, time_budget_s=local_search_budget_s, seed=0), scenarios
        )
        rows["local-search"] = statistics.mean(search.delays)
        rows["local_search_ms"] = 1e3 * statistics.median(search.seconds)
        rows["local_search_cpu_ms"] = 1e3 * search.median_cpu_seconds
    return rows


def size_row(
    model: LOGNN, users: int, servers: int, count: int, seed: int, local_search_budget_s: float | None
) -> dict:
    scenarios = paper_instances(users, servers, count, seed * 1_000_003 + users * 1_000 + servers)
    row = {"users": users, "servers": servers, "instances": count, "paper_lognn": PAPER_LOGNN.get(servers)}
    row.update(pipeline_delays(model, scenarios))
    row.update(reference_delays(scenarios, local_search_budget_s))
    return row


def median_ms(model: LOGNN, scenario: Scenario, pipeline: str, threads: int, repeats: int) -> tuple[float, float]:
    """Median wall and CPU milliseconds of normalise + forward + post-processing for one scenario.

    The CPU time is the process's own, so it stays meaningful on a machine shared with
    other jobs, where the wall time also counts the waits for a core.
    """
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        batch = scenario.as_batch()
        for _ in range(3):
            allocate(model, batch, pipeline)
        wall, cpu = [], []
        for _ in range(repeats):
            started, started_cpu = time.perf_counter(), time.process_time()
            allocate(model, batch, pipeline)
            wall.append(time.perf_counter() - started)
            cpu.append(time.process_time() - started_cpu)
    finally:
        torch.set_num_threads(previous)
    return 1e3 * statistics.median(wall), 1e3 * statistics.median(cpu)


def timing_rows(model: LOGNN, repeats: int, default_threads: int) -> list[dict]:
    users, servers = TIMING_SIZE
    scenario = paper_instances(users, servers, 1, BENCH_SEED)[0]
    rows = []
    for pipeline in PIPELINES:
        wall_1, cpu_1 = median_ms(model, scenario, pipeline, 1, repeats)
        wall_default, _ = median_ms(model, scenario, pipeline, default_threads, repeats)
        rows.append(
            {"pipeline": pipeline, "ms_1_thread": wall_1, "cpu_ms_1_thread": cpu_1, "ms_default_threads": wall_default}
        )
    return rows


def run(
    model: LOGNN, quick: bool, local_search_budget_s: float | None, seed: int = BENCH_SEED, progress: bool = True
) -> dict:
    servers_list = QUICK_SERVERS if quick else FULL_SERVERS
    count = 5 if quick else 30
    model.eval()
    tables = {}
    for ratio in (3, 2):
        rows = []
        for servers in servers_list:
            rows.append(size_row(model, ratio * servers, servers, count, seed, local_search_budget_s))
            if progress:
                print(f"  N={ratio * servers} M={servers} done", flush=True)
        tables[f"N={ratio}M"] = rows
    users, servers = GENERALISATION
    tables["generalisation"] = [size_row(model, users, servers, 3 if quick else 10, seed, local_search_budget_s)]
    default_threads = torch.get_num_threads()
    timing = timing_rows(model, 10 if quick else 50, default_threads)
    return {
        "tables": tables,
        "timing": timing,
        "default_threads": default_threads,
        "quick": quick,
        "local_search_budget_s": local_search_budget_s,
        "load_average": " ".join(f"{value:.2f}" for value in os.getloadavg()),
    }


def quality_summary(model: LOGNN, quick: bool = True, local_search_budget_s: float | None = 0.3) -> dict:
    """The figures a model store manifest records about a model (see docs/BENCHMARKS.md)."""
    result = run(model, quick, local_search_budget_s, progress=False)
    summary = {"quick": quick, "pipeline": DEFAULT_PIPELINE, "n3m": {}, "n2m": {}}
    for key, name in (("N=3M", "n3m"), ("N=2M", "n2m")):
        for row in result["tables"][key]:
            entry = {"mean_delay": round(row[DEFAULT_PIPELINE], 4)}
            if "local-search" in row:
                entry["local_search"] = round(row["local-search"], 4)
                entry["ratio_to_local_search"] = round(row[DEFAULT_PIPELINE] / row["local-search"], 4)
            summary[name][f"M={row['servers']}"] = entry
    timing = next(row for row in result["timing"] if row["pipeline"] == DEFAULT_PIPELINE)
    summary["ms_90x30_1_thread"] = round(timing["ms_1_thread"], 3)
    summary["cpu_ms_90x30_1_thread"] = round(timing["cpu_ms_1_thread"], 3)
    return summary


def _format(value) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.3f}"
    return str(value)


def markdown(result: dict) -> str:
    has_reference = any("local-search" in row for rows in result["tables"].values() for row in rows)
    columns = ["servers", "users", "paper_lognn", "equal-split", *PIPELINES]
    if has_reference:
        columns.append("local-search")
    lines = []
    for title, rows in result["tables"].items():
        lines += [f"### Mean delay per user, {title}", ""]
        header = ["M", "N", "paper LOGNN", "equal-split", *PIPELINES]
        if has_reference:
            header += ["local-search", f"{DEFAULT_PIPELINE} / local-search", "local-search median wall / CPU ms"]
        lines += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
        for row in rows:
            cells = [_format(row.get(name)) for name in columns]
            if has_reference:
                cells += [
                    f"{row[DEFAULT_PIPELINE] / row['local-search']:.3f}",
                    f"{row['local_search_ms']:.1f} / {row['local_search_cpu_ms']:.1f}",
                ]
            lines.append("| " + " | ".join(cells) + " |")
        if has_reference:
            ratios = [row[DEFAULT_PIPELINE] / row["local-search"] for row in rows]
            lines += [
                "",
                f"{DEFAULT_PIPELINE} / local-search: mean {statistics.mean(ratios):.3f}, worst {max(ratios):.3f}",
            ]
        lines.append("")
    users, servers = TIMING_SIZE
    threads = result["default_threads"]
    lines += [
        f"### Median time of one scenario (normalise + forward + feasible output), N={users}, M={servers}",
        "",
        f"| pipeline | wall ms, 1 thread | CPU ms, 1 thread | wall ms, {threads} threads |",
        "|---|---|---|---|",
    ]
    for row in result["timing"]:
        lines.append(
            f"| {row['pipeline']} | {row['ms_1_thread']:.2f} | {row['cpu_ms_1_thread']:.2f} | "
            f"{row['ms_default_threads']:.2f} |"
        )
    lines += ["", f"load average while timing: {result['load_average']}"]
    return "\n".join(lines) + "\n"


def register(kinds) -> None:
    parser = kinds.add_parser(
        "quality", help="delay of the learned allocator per size, beside the paper and local search"
    )
    parser.add_argument(
        "--quick", action="store_true", help="5 instances at M in {2, 5, 15, 30} instead of 30 at 18 sizes"
    )
    parser.add_argument("--model-store", type=Path, help="model store directory (default: the shipped one)")
    parser.add_argument("--version", help="model version (default: the active one)")
    parser.add_argument("--checkpoint", type=Path, help="a training run's best.pt instead of a store version")
    parser.add_argument(
        "--local-search-budget",
        type=float,
        default=0.3,
        help="time budget per instance of the local-search reference, in seconds",
    )
    parser.add_argument("--no-local-search", action="store_true", help="skip the local-search reference")
    parser.add_argument("--seed", type=int, default=BENCH_SEED)
    parser.add_argument("--out", type=Path, help="also write the markdown tables to this file")
    parser.add_argument(
        "--layout", action="store_true", help="also time one attention layer in the dense and the edge-list layout"
    )
    parser.set_defaults(handler=run_quality)


def load_model(args: argparse.Namespace) -> tuple[LOGNN, str]:
    """The model a bench command names: a training checkpoint, a store version or the active one."""
    if args.checkpoint is not None:
        return model_from_checkpoint(args.checkpoint).eval(), f"checkpoint {args.checkpoint}"
    store = open_store(args.model_store or DEFAULT_ROOT)
    loaded = store.load(args.version) if args.version else store.active()
    if not isinstance(loaded.model, LOGNN):
        raise TypeError(f"model version {loaded.version} is not a LOGNN")
    return loaded.model.eval(), f"model version {loaded.version}"


def run_quality(args: argparse.Namespace) -> int:
    model, source = load_model(args)
    budget = None if args.no_local_search else args.local_search_budget
    started = time.perf_counter()
    load_before = " ".join(f"{value:.2f}" for value in os.getloadavg())
    result = run(model, args.quick, budget, args.seed)
    text = (
        f"## lognn bench quality{' --quick' if args.quick else ''} ({source}, "
        f"default pipeline {DEFAULT_PIPELINE}, local-search budget {budget} s)\n\n"
        + markdown(result)
        + f"\nwall time {time.perf_counter() - started:.0f} s; load average at the start {load_before}\n"
    )
    if args.layout:
        from service.bench.layout import layout_markdown, layout_rows

        text += "\n" + layout_markdown(layout_rows())
    print(text)
    if args.out is not None:
        args.out.write_text(text)
    return 0
