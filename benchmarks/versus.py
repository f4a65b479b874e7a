"""``lognn bench versus``: this tree's service against another commit's, side by side in one run.

A change to the request path is judged against its baseline measured in the same run, not
against a figure from an earlier day. This benchmark starts three uvicorn subprocesses on free
127.0.0.1 ports: the minimal floor (:mod:`benchmarks.floor`), ``lognn serve`` of a baseline
source tree (``--baseline``, e.g. ``git worktree add /tmp/baseline <commit>``; its working
directory comes first on Python's path, so its own packages answer) and ``lognn serve`` of
this tree, each with default settings over its own copy of the same model store. One client
then posts the 90 x 30 dense body to the three in turn, in interleaved rounds, and the
throughput phase of ``lognn bench http`` (``--clients`` threads) runs on each in the same
rounds. Reported: p50 and p99 per server, their ratios to the floor's p50, answers per second
and their ratio to the floor's.
"""

from __future__ import annotations

import argparse
import statistics
from contextlib import ExitStack
from pathlib import Path
from typing import TYPE_CHECKING

from benchmarks import servers
from benchmarks.cells import dense_cell, request_bytes
from benchmarks.harness import add_results_option, write_results
from benchmarks.http import answers_per_s, latency_summary, timed_posts

if TYPE_CHECKING:
    import httpx

SERVERS = ("floor", "baseline", "this tree")


def register(kinds: argparse._SubParsersAction) -> None:
    parser = kinds.add_parser("versus", help="this tree's /allocate against another source tree's, beside the floor")
    parser.add_argument(
        "--baseline", type=Path, required=True, help="the baseline's source tree (a checkout of another commit)"
    )
    parser.add_argument("--requests", type=int, default=400, help="measured 90 x 30 requests per server (bounded)")
    parser.add_argument("--rounds", type=int, default=8, help="interleaved rounds the requests are split into")
    parser.add_argument("--clients", type=int, default=16, help="concurrent clients of the throughput phase")
    parser.add_argument("--throughput-s", type=float, default=3.0, help="seconds per server and round of that phase")
    parser.add_argument("--model-store", type=Path, default=None, help="store to copy (default: the shipped one)")
    add_results_option(parser, "versus")
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    import httpx

    if not (args.baseline / "service" / "cli.py").is_file():
        raise SystemExit(f"{args.baseline} is not a source tree of this service (no service/cli.py)")
    body = request_bytes(dense_cell(90, 30), True)
    stores = [servers.store_copy(args.model_store) for _ in range(2)]
    try:
        with ExitStack() as stack:
            urls = {
                "floor": stack.enter_context(servers.floor()),
                "baseline": stack.enter_context(servers.service_of(args.baseline.resolve(), stores[0], {})),
                "this tree": stack.enter_context(servers.service(stores[1])),
            }
            clients = {name: stack.enter_context(httpx.Client(base_url=url, timeout=120)) for name, url in urls.items()}
            figures = _measure(urls, clients, body, args)
    finally:
        for store in stores:
            servers.remove_store(store)
    figures["baseline"] = str(args.baseline)
    _print(figures)
    write_results(args, figures)
    return 0


def _measure(urls: dict[str, str], clients: dict[str, httpx.Client], body: bytes, args: argparse.Namespace) -> dict:
    per_round = max(1, args.requests // args.rounds)
    times: dict[str, list[float]] = {name: [] for name in SERVERS}
    for name in SERVERS:
        timed_posts(clients[name], body, 10)
    for _ in range(args.rounds):
        for name in SERVERS:
            times[name] += timed_posts(clients[name], body, per_round)
    rates: dict[str, list[float]] = {name: [] for name in SERVERS}
    for _ in range(2):
        for name in SERVERS:
            rates[name].append(answers_per_s(urls[name], body, args.clients, args.throughput_s))
    latency = {name: latency_summary(times[name]) for name in SERVERS}
    floor_p50, floor_rate = latency["floor"]["p50_ms"], statistics.median(rates["floor"])
    rows = {}
    for name in SERVERS:
        rate = statistics.median(rates[name])
        rows[name] = {
            **latency[name],
            "ratio_p50": latency[name]["p50_ms"] / floor_p50,
            "ratio_p99_to_floor_p50": latency[name]["p99_ms"] / floor_p50,
            "answers_per_s": rate,
            "throughput_ratio": rate / floor_rate,
        }
    return {"payload": "dense 90x30", "clients": args.clients, "servers": rows}


def _print(figures: dict) -> None:
    print(f"\n90x30 dense; throughput at {figures['clients']} clients; baseline {figures['baseline']}")
    print("\n| server | p50 | p99 | p50 / floor p50 | p99 / floor p50 | answers/s | / floor |")
    print("|---|---|---|---|---|---|---|")
    for name, row in figures["servers"].items():
        print(
            f"| {name} | {row['p50_ms']:.2f} ms | {row['p99_ms']:.2f} ms | {row['ratio_p50']:.2f} | "
            f"{row['ratio_p99_to_floor_p50']:.2f} | {row['answers_per_s']:.0f} | {row['throughput_ratio']:.2f} |"
        )
