"""``lognn bench adapt``: does one default fine-tune on recent traffic close the gap on a family?

Per family, as a user would: a real server on 127.0.0.1 over a private copy of the store,
serving the base (the shipped active version, or ``--base``: a version of the shipped store or a
checkpoint file); ``--requests`` cells of that family sent to ``/allocate``; then one ``POST
/finetune`` with every default, followed to its end. Reported per family: the gap of ``lognn``
to ``local-search`` on fresh cells of the family before and after (the version the job
published, or the base when it did not), the share of the gap closed, the job's outcome with
the publish gate's reason, the worst reference family's change and the job's wall time. Markdown
on stdout, the rows in ``benchmarks/results/adapt.json``.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import httpx
import torch

from benchmarks import servers
from benchmarks.cells import request_body
from benchmarks.harness import add_results_option, run_entry, write_results
from service.core.data import FAMILIES, reference_set
from service.core.evaluation import model_allocator
from service.core.model import LOGNN
from service.core.problem import Scenario
from service.infra.storage import load_checkpoint, model_from_checkpoint, open_store, publish_model
from service.solvers.local_search import local_search

TRAFFIC_SEED = 8080
TEST_SEED = 9090
# Bounds of the run: the job's wall time, and the seconds between polls of it.
JOB_TIMEOUT_S = 1800.0
POLL_S = 1.0


def ratio_to_local_search(model: LOGNN, cells: list[Scenario], reference_delays: list[float]) -> dict:
    """Mean and worst ratio of the model's ``lognn`` answer to the reference delays on ``cells``."""
    network = model_allocator(model)
    ours = run_entry(lambda cell, _: network(cell), cells)
    ratios = [mine / theirs for mine, theirs in zip(ours.delays, reference_delays, strict=True)]
    return {"mean_ratio": statistics.fmean(ratios), "worst_ratio": max(ratios)}


def share_closed(before: float, after: float) -> float | None:
    """The share of the gap to local search (ratio - 1) the fine-tune closed; None without a gap."""
    return (before - after) / (before - 1) if before > 1 else None


def base_store(base: str | None) -> Path:
    """A private store copy serving the base: the shipped active version, another version of
    it, or a checkpoint file published into the copy as a new version."""
    root = servers.store_copy(None)
    store = open_store(root)
    if base is None:
        return root
    if base in store.version_ids():
        store.activate(base)
        return root
    path = Path(base)
    if not path.is_file():
        raise SystemExit(f"--base {base}: neither a version of the shipped store nor a checkpoint file")
    checkpoint = load_checkpoint(path)
    training_data = {"source": f"checkpoint {path}", "train_config": checkpoint.get("train_config") or {}}
    cells = reference_set("paper", 4)
    publish_model(
        store, model_from_checkpoint(path), parent=None, held_out=cells, training_data=training_data, activate=True
    )
    return root


def served_model(root: Path, version: str) -> LOGNN:
    model = open_store(root).load(version).model
    if not isinstance(model, LOGNN):
        raise TypeError(f"model version {version} is not a LOGNN")
    return model.eval()


def send_traffic(client: httpx.Client, family: str, count: int) -> None:
    """``count`` cells of ``family`` to ``/allocate`` (one request each, bounded by ``count``)."""
    generator = torch.Generator().manual_seed(TRAFFIC_SEED)
    for _ in range(count):
        client.post("/allocate", json=request_body(FAMILIES[family](generator), dense=False)).raise_for_status()


def follow_fine_tune(client: httpx.Client, body: dict) -> tuple[dict, float]:
    """``POST /finetune`` with ``body`` and the job's final record, with the seconds it took."""
    started = time.monotonic()
    accepted = client.post("/finetune", json=body)
    accepted.raise_for_status()
    url = accepted.json()["status_url"]
    while time.monotonic() - started < JOB_TIMEOUT_S:
        job = client.get(url).json()
        if job["status"] not in ("queued", "running"):
            return job, time.monotonic() - started
        time.sleep(POLL_S)
    raise TimeoutError(f"fine-tune {url} still running after {JOB_TIMEOUT_S:g} s")


def adapt_one(family: str, args: argparse.Namespace) -> dict:
    """One family's row: serve the base, send the traffic, fine-tune (by default), compare."""
    test = reference_set(family, args.test_cells, seed=TEST_SEED)
    reference = run_entry(lambda cell, _: local_search(cell, time_budget_s=args.local_search_budget, seed=0), test)
    root = base_store(args.base)
    try:
        base_version = open_store(root).active_version()
        assert base_version is not None
        with servers.service(root) as url, httpx.Client(base_url=url, timeout=120) as client:
            send_traffic(client, family, args.requests)
            job, seconds = follow_fine_tune(client, {"steps": args.finetune_steps} if args.finetune_steps else {})
        before = ratio_to_local_search(served_model(root, base_version), test, reference.delays)
        published = job["status"] == "succeeded"
        after_model = served_model(root, job["model_version"] if published else base_version)
        after = ratio_to_local_search(after_model, test, reference.delays)
    finally:
        servers.remove_store(root)
    validation = job.get("validation") or {}
    changes = {name: figures["change"] for name, figures in (validation.get("reference") or {}).items()}
    worst = max(changes, key=lambda name: changes[name] or 0.0) if changes else None
    return {
        "family": family,
        "base_version": base_version,
        "requests": args.requests,
        "data": job.get("data"),
        "before": before,
        "after": after,
        "gap_closed": share_closed(before["mean_ratio"], after["mean_ratio"]),
        "status": job["status"],
        "published": published,
        "reason": validation.get("reason") or job.get("error"),
        "held_out_change": validation.get("change"),
        "worst_reference": {"family": worst, "change": changes[worst]} if worst else None,
        "steps_run": len(job.get("loss") or []),
        "job_s": round(seconds, 1),
    }


def markdown(rows: list[dict], base: str) -> str:
    lines = [
        f"## lognn bench adapt (base: {base})",
        "",
        "| family | lognn / local-search before | after | gap closed | job | worst reference change | steps | job s |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for row in rows:
        closed = "-" if row["gap_closed"] is None else f"{row['gap_closed']:.0%}"
        worst = row["worst_reference"]
        worst_text = f"{worst['family']} x{worst['change']:.4f}" if worst and worst["change"] is not None else "-"
        lines.append(
            f"| {row['family']} | {row['before']['mean_ratio']:.3f} / {row['before']['worst_ratio']:.3f} "
            f"| {row['after']['mean_ratio']:.3f} / {row['after']['worst_ratio']:.3f} | {closed} "
            f"| {row['status']} | {worst_text} | {row['steps_run']} | {row['job_s']} |"
        )
    lines += ["", *(f"- {row['family']}: {row['reason']}" for row in rows)]
    return "\n".join(lines) + "\n"


def register(kinds: argparse._SubParsersAction) -> None:
    parser = kinds.add_parser(
        "adapt",
        help="per family: serve the base, send its traffic, one default fine-tune, the gap before and after",
    )
    which = parser.add_mutually_exclusive_group(required=True)
    which.add_argument("--family", action="append", choices=list(FAMILIES), help="a family (repeatable)")
    which.add_argument("--all", action="store_true", help="every scenario family")
    parser.add_argument(
        "--base", help="version of the shipped store or checkpoint file to start from (default: active)"
    )
    parser.add_argument("--requests", type=int, default=200, help="cells of the family sent to /allocate")
    parser.add_argument("--test-cells", type=int, default=12, help="fresh cells of the family to score on")
    parser.add_argument("--local-search-budget", type=float, default=1.0, help="seconds per local-search cell")
    parser.add_argument("--finetune-steps", type=int, help="steps of the job (default: the service's; for quick runs)")
    add_results_option(parser, "adapt")
    parser.set_defaults(handler=run_adapt)


def run_adapt(args: argparse.Namespace) -> int:
    torch.set_num_threads(1)
    families = list(FAMILIES) if args.all else args.family
    rows = []
    for family in families:
        print(f"adapt: {family}", file=sys.stderr, flush=True)
        rows.append(adapt_one(family, args))
    print(markdown(rows, args.base or "the shipped active version"))
    write_results(args, {"base": args.base or "shipped active", "rows": rows})
    return 0
