"""``lognn bench adapt``: does a fine-tune on recent traffic close the gap on a family the model is weak on?

The run follows what a fine-tune job does, without HTTP: a base model trained on the paper's
draw alone (a checkpoint, or one trained here for ``--base-steps``) is fine-tuned on
``--requests`` cells of one family (``--family``, path loss by default) through the service's
own recipe: a seeded held-out split, ``fine_tune`` for ``--steps`` steps and the publish gate
against the store's reference set. It reports the gate's decision with its figures, and the
ratio to ``local-search`` on fresh cells of that family before and after, as markdown and in
the result file (``benchmarks/results/adapt.json`` by default).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

from benchmarks.harness import add_results_option, run_entry, write_results
from model_store import SHIPPED_ROOT
from service.core.data import FAMILIES, reference_set
from service.core.evaluation import model_allocator
from service.core.model import LOGNN
from service.core.training import (
    PublishGate,
    TrainConfig,
    fine_tune,
    fine_tune_config,
    fit,
    split_held_out,
    trained_families,
)
from service.infra.storage import load_checkpoint, model_from_checkpoint
from service.infra.storage import reference_set as store_reference_set
from service.solvers.local_search import local_search

TRAFFIC_SEED = 8080
TEST_SEED = 9090


def paper_only_base(steps: int, seed: int) -> LOGNN:
    """A LOGNN trained on the paper's draw alone, for ``steps`` steps."""
    config = TrainConfig(
        steps=steps, learning_rate=1e-3, eval_every=steps, held_out=2, families={"paper": 1.0}, seed=seed
    )
    model = LOGNN()
    result = fit(model, config.mixture(), config, config.validation_set())
    model.load_state_dict(result.best_state)
    return model.eval()


def ratio_to_local_search(model: LOGNN, cells: list, budget_s: float) -> dict:
    """Mean and worst ratio of the model's ``lognn`` answer to local-search's on ``cells``."""
    network = model_allocator(model)
    ours = run_entry(lambda cell, _: network(cell), cells)
    theirs = run_entry(lambda cell, _: local_search(cell, time_budget_s=budget_s, seed=0), cells)
    ratios = ours.ratios_to(theirs)
    return {"mean_ratio": statistics.fmean(ratios), "worst_ratio": max(ratios)}


def run(
    base: LOGNN,
    family: str,
    requests: int,
    steps: int,
    learning_rate: float,
    test_cells: int,
    store: Path,
    budget_s: float,
    replay_families: dict[str, float] | None,
) -> dict:
    generator = torch.Generator().manual_seed(TRAFFIC_SEED)
    traffic = [FAMILIES[family](generator) for _ in range(requests)]
    train, held_out = split_held_out(traffic, 0.25, seed=0)
    config = fine_tune_config(
        steps=steps,
        learning_rate=learning_rate,
        seed=0,
        threads=1,
        train_count=len(train),
        replay_families=replay_families,
    )
    test = reference_set(family, test_cells, seed=TEST_SEED)
    before = ratio_to_local_search(base, test, budget_s)
    started = time.perf_counter()
    outcome = fine_tune(base, train, held_out, config, reference=store_reference_set(store), gate=PublishGate())
    seconds = time.perf_counter() - started
    after = ratio_to_local_search(outcome.candidate, test, budget_s)
    return {
        "family": family,
        "requests": requests,
        "train": len(train),
        "held_out": len(held_out),
        "steps": steps,
        "learning_rate": learning_rate,
        "fine_tune_s": round(seconds, 1),
        "before": before,
        "after": after,
        "gate": outcome.report.as_record(),
    }


def markdown(result: dict) -> str:
    gate = result["gate"]
    lines = [
        f"### Adaptation: {result['requests']} {result['family']} requests ({result['train']} trained on, "
        f"{result['held_out']} held out), {result['steps']} steps at lr {result['learning_rate']}, "
        f"{result['fine_tune_s']} s",
        "",
        "| model | mean ratio to local-search | worst cell |",
        "|---|---|---|",
        f"| base (paper draw only) | {result['before']['mean_ratio']:.3f} | {result['before']['worst_ratio']:.3f} |",
        f"| fine-tuned candidate | {result['after']['mean_ratio']:.3f} | {result['after']['worst_ratio']:.3f} |",
        "",
        f"Gate: **{gate['decision']}**: {gate['reason']}",
        "",
        "| reference family | active mean delay | candidate mean delay | change |",
        "|---|---|---|---|",
    ]
    for family, figures in gate["reference"].items():
        lines.append(f"| {family} | {figures['active']:.4g} | {figures['candidate']:.4g} | {figures['change']:.4f} |")
    return "\n".join(lines) + "\n"


def register(kinds: argparse._SubParsersAction) -> None:
    parser = kinds.add_parser(
        "adapt",
        help="fine-tune a paper-only model on one family's traffic, through the gate",
    )
    parser.add_argument("--base", type=Path, help="checkpoint of the base model (default: train a paper-only one)")
    parser.add_argument("--base-steps", type=int, default=3000, help="steps of the paper-only base trained here")
    parser.add_argument("--family", default="pathloss", choices=list(FAMILIES), help="the traffic's family")
    parser.add_argument("--requests", type=int, default=200, help="cells of recent traffic")
    parser.add_argument("--steps", type=int, default=300, help="fine-tune steps")
    parser.add_argument("--lr", type=float, default=5e-4, dest="learning_rate", help="fine-tune learning rate")
    parser.add_argument("--test-cells", type=int, default=12, help="fresh cells of the family to score on")
    parser.add_argument("--model-store", type=Path, default=SHIPPED_ROOT, help="store whose reference set gates")
    parser.add_argument("--local-search-budget", type=float, default=0.3, help="seconds per local-search cell")
    add_results_option(parser, "adapt")
    parser.set_defaults(handler=run_adapt)


def run_adapt(args: argparse.Namespace) -> int:
    torch.set_num_threads(1)
    if args.base is not None:
        base, source = model_from_checkpoint(args.base).eval(), f"checkpoint {args.base}"
        families = trained_families(load_checkpoint(args.base).get("train_config") or {})
    else:
        print(f"training a paper-only base for {args.base_steps} steps", file=sys.stderr, flush=True)
        base, source = paper_only_base(args.base_steps, seed=0), f"paper-only base trained for {args.base_steps} steps"
        families = {"paper": 1.0}
    # The fine-tune replays what the base was trained on, as the service's jobs do.
    result = run(
        base,
        args.family,
        args.requests,
        args.steps,
        args.learning_rate,
        args.test_cells,
        args.model_store,
        args.local_search_budget,
        families,
    )
    result["base"] = source
    print(f"## lognn bench adapt ({source})\n\n" + markdown(result))
    write_results(args, result)
    return 0
