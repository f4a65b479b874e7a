"""``lognn bench ...``: quality, gap, adapt, http, batch, scale, profile, paper, solver, start-up, torchrun, replica and
versus benchmarks (docs/BENCHMARKS.md). A package beside the service: it calls the service down, and
the service never imports it (``service.cli`` hands ``lognn bench`` over). Each command prints
markdown and writes its figures to a result file under ``benchmarks/results/``
(:func:`benchmarks.harness.write_results`)."""

from __future__ import annotations

import argparse
import importlib
import shlex
from collections.abc import Sequence

from clients.help import HelpfulParser

# Imported when the parser is built, not with the package: the floor servers
# (benchmarks.floor) import this package and must not pay for torch.
BENCH_MODULES = (
    "quality",
    "gap",
    "adapt",
    "http",
    "batch",
    "scale",
    "profile",
    "paper",
    "solvers",
    "startup",
    "torchrun",
    "replicas",
    "versus",
)


def build_parser() -> argparse.ArgumentParser:
    parser = HelpfulParser(prog="lognn bench", description="run a benchmark (see docs/BENCHMARKS.md)")
    kinds = parser.add_subparsers(dest="bench", required=True, metavar="BENCHMARK")
    for name in BENCH_MODULES:
        importlib.import_module(f"{__name__}.{name}").register(kinds)
    return parser


def main(argv: Sequence[str]) -> int:
    args = build_parser().parse_args(list(argv))
    args.command_line = shlex.join(["lognn", "bench", *argv])
    return int(args.handler(args) or 0)
