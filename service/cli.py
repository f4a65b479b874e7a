"""The ``lognn`` console script: one parser, each command group registered by its own module."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from clients import cli as client_commands
from service import bench
from service.commands import serve, train

# Each module exposes ``register(subparsers)``, adding its commands with
# ``set_defaults(handler=...)``; a handler takes the parsed args and returns an exit code.
COMMAND_MODULES = (serve, train, bench, client_commands)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="lognn", description="LOGNN edge-computing allocation service")
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for module in COMMAND_MODULES:
        module.register(subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.handler(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
