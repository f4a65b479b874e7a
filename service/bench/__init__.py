"""``lognn bench ...``: quality, adapt, http, batch, scale, profile, paper, solver, start-up, torchrun and replica
benchmarks (docs/BENCHMARKS.md)."""

from __future__ import annotations

import argparse

from . import adapt, batch, http, paper, profile, quality, replicas, scale, solvers, startup, torchrun

BENCH_MODULES = (quality, adapt, http, batch, scale, profile, paper, solvers, startup, torchrun, replicas)


def register(subparsers: argparse._SubParsersAction) -> None:
    bench = subparsers.add_parser("bench", help="run a benchmark (see docs/BENCHMARKS.md)")
    kinds = bench.add_subparsers(dest="bench", required=True, metavar="BENCHMARK")
    for module in BENCH_MODULES:
        module.register(kinds)
