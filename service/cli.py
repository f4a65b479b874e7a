"""The ``lognn`` console script: one parser, each command group registered by its own module.

Every parser shows each flag's default in its help (:class:`HelpfulParser`); results go to
stdout, progress bars and notes to stderr. Command groups of other installed packages (the
``benchmarks`` package's ``lognn bench``) are found by their ``lognn.commands`` entry point and
imported only when their command runs, so the service never imports them. The command modules
are imported the same way, only the one a command line names (all of them for ``--help``), so
``lognn --version`` and the client commands load neither torch nor the benchmarks.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence
from typing import TYPE_CHECKING

from clients.help import HelpfulParser, VersionAction, skip_httpx_cli

if TYPE_CHECKING:
    from importlib import metadata

# The module of each command. Each exposes ``register(subparsers)``, adding its commands with
# ``set_defaults(handler=...)``; a handler takes the parsed args and returns an exit code.
COMMAND_MODULES = {
    "serve": "service.commands.serve",
    "train": "service.commands.train",
    "trainer": "service.commands.trainer",
    "replicas": "service.commands.replicas",
    "allocate": "clients.cli",
    "finetune": "clients.cli",
    "models": "clients.cli",
    "health": "clients.cli",
    "simulate": "clients.cli",
}
EVERY_MODULE = list(dict.fromkeys(COMMAND_MODULES.values()))
DISTRIBUTION = "lognn-service"
# An entry point NAME = "module:main" in this group adds ``lognn NAME ...``, handed to main(argv).
PLUGIN_GROUP = "lognn.commands"


def plugin_commands() -> dict[str, metadata.EntryPoint]:
    from importlib import metadata

    return {entry.name: entry for entry in metadata.entry_points(group=PLUGIN_GROUP)}


def version_text() -> str:
    from importlib import metadata

    try:
        version = metadata.version(DISTRIBUTION)
    except metadata.PackageNotFoundError:  # a source checkout that was never installed
        version = "unknown (not installed)"
    return f"lognn {version}"


def modules_needed(arguments: Sequence[str]) -> list[str] | None:
    """The command modules a command line needs: its command's; none for a bare ``--version``;
    None (every one, and the plugins) otherwise, so that help and usage errors list them all."""
    command = next((word for word in arguments if not word.startswith("-")), None)
    if command in COMMAND_MODULES:
        return [COMMAND_MODULES[command]]
    if command is None and "--version" in arguments:
        return []
    return None


def build_parser(modules: Sequence[str] | None = None) -> argparse.ArgumentParser:
    """The parser with the commands of ``modules``; None: every command and plugin."""
    parser = HelpfulParser(prog="lognn", description="LOGNN edge-computing allocation service")
    parser.add_argument("--version", action=VersionAction, text=version_text, help="print the version and exit")
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for module in EVERY_MODULE if modules is None else modules:
        importlib.import_module(module).register(subparsers)
    if modules is None:
        # Listed for --help only: main() hands their arguments to the plugin's own parser.
        for name, entry in plugin_commands().items():
            subparsers.add_parser(
                name, help=f"commands of the {entry.module} package (lognn {name} --help)", add_help=False
            )
    return parser


def run_plugin(entry: metadata.EntryPoint, argv: Sequence[str]) -> int:
    try:
        plugin_main = entry.load()
    except ImportError as error:  # installed without its extra (e.g. matplotlib for benchmarks)
        print(f"lognn {entry.name} cannot load {entry.module} ({error}): pip install -e '.[bench]'", file=sys.stderr)
        return 2
    return int(plugin_main(argv) or 0)


def main(argv: Sequence[str] | None = None) -> int:
    skip_httpx_cli()
    arguments = list(sys.argv[1:] if argv is None else argv)
    # The entry points are read (importlib.metadata, a scan of every installed distribution)
    # only for a word that is none of this package's commands.
    builtin = not arguments or arguments[0] in COMMAND_MODULES or arguments[0].startswith("-")
    plugin = None if builtin else plugin_commands().get(arguments[0])
    if plugin is not None:
        return run_plugin(plugin, arguments[1:])
    args = build_parser(modules_needed(arguments)).parse_args(arguments)
    return int(args.handler(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
