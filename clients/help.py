"""The parser every ``lognn`` command is built with, the client's and the service's, so each
help states each flag's default once (standard library only: the client distribution has it),
its ``--version`` (read only when asked for) and :func:`skip_httpx_cli`."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from typing import Any


class DefaultOnceFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Appends ``(default: X)`` only where it says something: not when the help already names
    its default (``(default: the service's, 200)``), not for a default of None (the flag is
    unset and something else decides, which the help says), not for an on/off switch."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        if "(default" in text or action.default is None or action.nargs == 0:
            return text
        return super()._get_help_string(action)


class HelpfulParser(argparse.ArgumentParser):
    """An ArgumentParser whose help lists every default that is one; its subparsers are
    HelpfulParsers too (``add_subparsers`` builds them with the parent's class)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("formatter_class", DefaultOnceFormatter)
        super().__init__(*args, **kwargs)


class VersionAction(argparse.Action):
    """``--version``, whose text is computed only when the flag is given: reading a
    distribution's version imports importlib.metadata (about 50 ms), which no other command needs."""

    def __init__(
        self,
        option_strings: Sequence[str],
        text: Callable[[], str],
        dest: str = argparse.SUPPRESS,
        help: str | None = None,
    ) -> None:
        super().__init__(option_strings, dest=dest, default=argparse.SUPPRESS, nargs=0, help=help)
        self.text = text

    def __call__(
        self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: Any, option: Any = None
    ) -> None:
        parser._print_message(self.text() + "\n", sys.stdout)
        parser.exit()


def skip_httpx_cli() -> None:
    """Keep httpx from importing its own command line: ``import httpx`` imports ``httpx._main``
    whenever click, rich and pygments are installed (about 90 ms of a ``lognn health``), and no
    ``lognn`` command uses it. Called by the ``lognn`` scripts' ``main`` only, never on import of
    the client package, so a program that imports the client keeps httpx as it is; with it,
    ``httpx.main`` in this process is httpx's own "dependencies not installed" stub."""
    if "httpx" not in sys.modules:
        sys.modules.setdefault("httpx._main", None)  # type: ignore[arg-type]
