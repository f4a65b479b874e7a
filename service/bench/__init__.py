"""``lognn bench ...``: quality, http and paper benchmarks (docs/BENCHMARKS.md)."""

from __future__ import annotations

import importlib

BENCH_MODULES = ("service.bench.quality", "service.bench.http", "service.bench.paper")


def register(subparsers) -> None:
    bench = subparsers.add_parser("bench", help="run a benchmark (see docs/BENCHMARKS.md)")
    kinds = bench.add_subparsers(dest="bench", required=True, metavar="BENCHMARK")
    for name in BENCH_MODULES:
        importlib.import_module(name).register(kinds)
