"""The parser every ``lognn`` command is built with, the client's and the service's, so each
help states each flag's default once (standard library only: the client distribution has it)."""

from __future__ import annotations

import argparse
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
