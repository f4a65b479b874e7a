"""The ``lognn`` console script: every flag documented with its default, --version, and each
command line importing only its own command's module."""

import argparse
import importlib
import subprocess
import sys

import pytest

import benchmarks
from service.cli import COMMAND_MODULES, EVERY_MODULE, build_parser, modules_needed, version_text
from tests.conftest import REPO_ROOT


def parsers(parser: argparse.ArgumentParser, name: str = "lognn"):
    yield name, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub, child in action.choices.items():
                yield from parsers(child, f"{name} {sub}")


ALL = list(parsers(build_parser())) + list(parsers(benchmarks.build_parser(), "lognn bench"))[1:]


@pytest.mark.parametrize("name, parser", ALL, ids=[name for name, _ in ALL])
def test_every_flag_has_help_and_the_help_shows_defaults(name, parser):
    undocumented = [
        action.option_strings or action.dest
        for action in parser._actions
        if not isinstance(action, argparse._SubParsersAction) and not action.help
    ]
    assert undocumented == []
    assert isinstance(parser.formatter_class(name), argparse.ArgumentDefaultsHelpFormatter)


def stated_help(parser: argparse.ArgumentParser) -> dict[str, str]:
    """Each flag's help as the parser prints it, defaults expanded."""
    formatter = parser._get_formatter()
    return {
        "/".join(action.option_strings) or action.dest: formatter._expand_help(action)
        for action in parser._actions
        if action.help and not isinstance(action, argparse._SubParsersAction)
    }


@pytest.mark.parametrize("name, parser", ALL, ids=[name for name, _ in ALL])
def test_a_default_is_stated_once_and_none_is_never_one(name, parser):
    stated = stated_help(parser)
    assert [flag for flag, text in stated.items() if text.count("(default") > 1] == []
    assert [flag for flag, text in stated.items() if "(default: None)" in text or "(default: False)" in text] == []


def test_serve_help_names_the_settings_defaults():
    stated = stated_help(dict(ALL)["lognn serve"])
    assert stated["--host"].endswith("(default: $LOGNN_HOST, else 127.0.0.1)")
    assert stated["--port"].endswith("(default: $LOGNN_PORT, else 8000)")


def test_help_text_names_the_defaults():
    help_text = " ".join(dict(ALL)["lognn simulate"].format_help().split())
    assert "--steps STEPS" in help_text and "(default: 80)" in help_text
    assert "(default: runs/simulate)" in help_text


@pytest.mark.live  # runs the CLI in a child
def test_version_prints_and_exits_zero():
    done = subprocess.run(
        [sys.executable, "-m", "service.cli", "--version"], cwd=REPO_ROOT, capture_output=True, text=True, timeout=60
    )
    assert done.returncode == 0
    assert done.stdout.strip() == version_text() and done.stdout.startswith("lognn ")


def test_bench_paper_writes_under_runs_by_default():
    paper = dict(ALL)["lognn bench paper"]
    assert "runs/bench-paper-" in paper.format_help()
    assert paper.parse_args([]).out is None  # resolved to a fresh runs/bench-paper-<timestamp>


def test_each_command_is_registered_by_the_module_the_table_names():
    for module in EVERY_MODULE:
        parser = argparse.ArgumentParser()
        subparsers = parser.add_subparsers()
        importlib.import_module(module).register(subparsers)
        assert set(subparsers.choices) == {name for name, owner in COMMAND_MODULES.items() if owner == module}


@pytest.mark.parametrize(
    "arguments, modules",
    [
        (["--version"], []),
        (["health", "--url", "http://edge:8000"], ["clients.cli"]),
        (["serve", "--port", "9000"], ["service.commands.serve"]),
        (["--help"], None),
        (["no-such-command"], None),
    ],
)
def test_a_command_line_imports_only_its_commands_module(arguments, modules):
    assert modules_needed(arguments) == modules
