"""``lognn bench gap``: where ``lognn``'s gap to ``local-search`` comes from, by family.

On the cells ``lognn bench quality`` scores (its seed, ``--cells`` per family), the stages of
the default pipeline without the safety floor, each as the ratio of its mean delay to
local-search's (mean and worst cell):

- ``network``: each user on the network's largest-offload option at the network's powers,
  filled per server (pipeline ``associate``);
- ``moves xR``: then R rounds per 90 users (at most 48) of improving single-user moves, for
  every R of ``--rounds`` (the default pipeline uses ``MOVE_ROUNDS``);
- ``default``: the default pipeline (its moves, then per-server power control);
- ``search assoc.``: local-search's association at the network's powers, filled per server:
  near 1 where the gap is the association, above 1 where local search's power control matters.

and the share of users on local-search's option, for the network's association and for the
default pipeline's. Figures go to stdout as markdown and to ``benchmarks/results/gap.json``.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

from benchmarks.harness import add_results_option, write_results
from benchmarks.quality import BENCH_SEED, FAMILY_SEED, budget_seconds, load_model
from service.core.data import FAMILIES, reference_set
from service.core.evaluation import check
from service.core.model import LOGNN
from service.core.postprocess import (
    DEFAULT_PIPELINE,
    MOVE_ROUNDS,
    link_power,
    link_scores,
    network_association,
    network_choice,
    one_hot_allocation,
    rounds_for,
)
from service.core.problem import LOCAL, Batch, Scale, Scenario, denormalise, fill_server_power, improve, normalise
from service.solvers.local_search import choice_of, local_search


def canonical_choice(scale: Scale, num_links: int, raw: torch.Tensor) -> torch.Tensor | None:
    """A raw-unit association [N] in canonical link indices, or None where normalisation
    dropped a link it names."""
    to_canonical = torch.full((num_links + 1,), -1, dtype=torch.int64)
    to_canonical[scale.link_index] = torch.arange(scale.link_index.shape[0])
    mapped = torch.where(raw == LOCAL, LOCAL, to_canonical[torch.where(raw >= 0, raw, num_links)])
    return None if bool(((raw != LOCAL) & (mapped < 0)).any()) else mapped


def cell_figures(model: LOGNN, cell: Scenario, rounds: list[int], search_budget_s: float | None) -> dict:
    """One cell's delays (ratios to local-search) per stage, and the agreements."""
    batch = cell.as_batch()
    canonical, scale = normalise(batch)

    def ratio(choice: torch.Tensor, power: torch.Tensor) -> float:
        allocation = denormalise(one_hot_allocation(canonical, choice, power), scale).scenario(batch, 0)
        measurement = check(cell, allocation)
        if not measurement.feasible:
            raise RuntimeError(f"infeasible stage answer: {measurement.problems}")
        return measurement.mean_delay / search_delay

    search = local_search(cell, time_budget_s=search_budget_s, seed=0)
    search_delay = check(cell, search).mean_delay
    with torch.inference_mode():
        scores = link_scores(model, canonical)
    start, power = network_choice(canonical, scores), link_power(canonical, scores)
    figures = {"network": ratio(start, fill_server_power(canonical, start, power))}
    for count in rounds:
        moved = improve(canonical, start, power, rounds_for(canonical, count))
        figures[f"moves x{count}"] = ratio(moved, fill_server_power(canonical, moved, power))
    default_choice, default_power = network_association(canonical, scores, DEFAULT_PIPELINE)
    figures["default"] = ratio(default_choice, default_power)
    searched = canonical_choice(scale, cell.num_links, choice_of(cell, search))
    if searched is not None:
        figures["search assoc."] = ratio(searched, fill_server_power(canonical, searched, power))
        figures["agree network"] = agreement(canonical, start, searched)
        figures["agree default"] = agreement(canonical, default_choice, searched)
    return figures


def agreement(canonical: Batch, choice: torch.Tensor, reference: torch.Tensor) -> float:
    """The share of users whose option in ``choice`` is the one in ``reference``."""
    return float((choice == reference).double().mean()) if canonical.num_users else 1.0


def family_row(model: LOGNN, family: str, cells: int, rounds: list[int], search_budget_s: float | None) -> dict:
    """Mean and worst of every figure over the family's cells (agreements: mean and least)."""
    per_cell = [
        cell_figures(model, cell, rounds, search_budget_s)
        for cell in reference_set(family, cells, seed=FAMILY_SEED + BENCH_SEED)
    ]
    row: dict = {"family": family, "cells": len(per_cell)}
    for name in per_cell[0]:
        values = [figures[name] for figures in per_cell if name in figures]
        worst = min(values) if name.startswith("agree") else max(values)
        row[name] = {"mean": statistics.fmean(values), "worst": worst, "cells": len(values)}
    return row


def markdown(rows: list[dict]) -> str:
    names = [name for name in rows[0] if name not in ("family", "cells")]
    lines = [
        "| family | cells | " + " | ".join(names) + " |",
        "|" + "---|" * (len(names) + 2),
    ]
    for row in rows:
        figures = [f"{row[name]['mean']:.3f} / {row[name]['worst']:.3f}" if name in row else "-" for name in names]
        lines.append(f"| {row['family']} | {row['cells']} | " + " | ".join(figures) + " |")
    return "\n".join(lines) + "\n"


def register(kinds: argparse._SubParsersAction) -> None:
    parser = kinds.add_parser(
        "gap",
        help="where lognn's gap to local search comes from: association moves, power control",
    )
    parser.add_argument("--families", nargs="+", default=list(FAMILIES), choices=list(FAMILIES), help="families to run")
    parser.add_argument("--cells", type=int, default=8, help="cells per family (bench quality's, from its seed)")
    parser.add_argument("--rounds", type=int, nargs="+", default=[3, MOVE_ROUNDS], help="move rounds per 90 users")
    parser.add_argument(
        "--local-search-budget",
        type=budget_seconds,
        default=None,
        help="seconds per cell of the reference ('none': search until a local optimum, whatever the load)",
    )
    parser.add_argument("--model-store", type=Path, help="model store directory (default: the shipped one)")
    parser.add_argument("--version", help="model version (default: the active one)")
    parser.add_argument("--checkpoint", type=Path, help="a training run's best.pt instead of a store version")
    add_results_option(parser, "gap")
    parser.set_defaults(handler=run_gap)


def run_gap(args: argparse.Namespace) -> int:
    model, source = load_model(args)
    torch.set_num_threads(1)
    started = time.perf_counter()
    rows = []
    for family in args.families:
        rows.append(family_row(model, family, args.cells, args.rounds, args.local_search_budget))
        print(f"  family {family} done", file=sys.stderr, flush=True)
    print(
        f"## lognn bench gap ({source}, default pipeline {DEFAULT_PIPELINE}, local-search budget "
        f"{'none' if args.local_search_budget is None else f'{args.local_search_budget} s'}): ratio to local-search (mean / worst cell), agreement (mean / least)\n\n"
        + markdown(rows)
        + f"\nwall time {time.perf_counter() - started:.0f} s\n"
    )
    write_results(args, {"model": source, "families": rows, "local_search_budget_s": args.local_search_budget})
    return 0
