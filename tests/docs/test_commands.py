"""Every ``lognn`` command line in the docs' code blocks parses with the command's own parser
(so no flag or command is misspelt or gone), and docs/BENCHMARKS.md has a section for every
``lognn bench`` benchmark, naming its command and the result file its table comes from."""

import argparse
import contextlib
import io
import re
import shlex

import pytest

import benchmarks
from service.cli import build_parser
from tests.conftest import REPO_ROOT

DOCUMENTS = [REPO_ROOT / "README.md", *sorted((REPO_ROOT / "docs").glob("*.md"))]
BENCHMARKS = (REPO_ROOT / "docs" / "BENCHMARKS.md").read_text()


def code_lines(text: str) -> list[str]:
    """The lines of fenced sh/bash blocks and of indented blocks, continuations joined."""
    blocks = [body for kind, body in re.findall(r"```(\w*)\n(.*?)```", text, re.S) if kind in ("sh", "bash", "")]
    blocks += [
        "\n".join(line[4:] for line in block.splitlines()) for block in re.findall(r"(?:^    \S.*\n)+", text, re.M)
    ]
    return [line.strip() for block in blocks for line in block.replace("\\\n", " ").splitlines()]


def lognn_arguments(line: str) -> list[str] | None:
    """The arguments of a command line that runs ``lognn`` (after any ``VAR=value``) or
    ``... -m service.cli`` / ``-m service``; None for any other line."""
    words = re.sub(r"^(\w+=\S*\s+)*", "", line).split()
    if words and re.fullmatch(r"(\S*/)?lognn", words[0]):
        start = 1
    elif re.search(r"\s-m service(\.cli)?\s", line):
        start = None
    else:
        return None
    words = shlex.split(re.sub(r"^(\w+=\S*\s+)*", "", line), comments=True)
    if start is None:
        module = words.index("-m")
        start = module + 2
    rest = words[start:]
    return rest[: rest.index("&")] if "&" in rest else rest


COMMANDS = [
    (document.name, arguments)
    for document in DOCUMENTS
    for line in code_lines(document.read_text())
    if (arguments := lognn_arguments(line))
]


def parses(arguments: list[str]) -> str | None:
    """None when the arguments parse, else argparse's complaint."""
    parser = benchmarks.build_parser() if arguments[0] == "bench" else build_parser()
    words = arguments[1:] if arguments[0] == "bench" else arguments
    stderr = io.StringIO()
    try:
        with contextlib.redirect_stderr(stderr), contextlib.redirect_stdout(io.StringIO()):
            parser.parse_args(words)
    except SystemExit as exit:
        return None if exit.code == 0 else stderr.getvalue().strip().splitlines()[-1]
    return None


def bench_names() -> list[str]:
    kinds = next(a for a in benchmarks.build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    return sorted(kinds.choices)


def test_the_docs_have_the_commands_this_test_expects():
    assert len(COMMANDS) >= 30
    assert {arguments[0] for _, arguments in COMMANDS} >= {"serve", "train", "allocate", "bench", "simulate"}


@pytest.mark.parametrize(("document", "arguments"), COMMANDS, ids=lambda v: " ".join(v) if isinstance(v, list) else v)
def test_every_documented_command_parses(document, arguments):
    assert parses(arguments) is None, f"{document}: lognn {' '.join(arguments)}: {parses(arguments)}"


def test_every_documented_activation_names_a_version_the_shipped_store_has():
    """A reader trying the docs on a fresh store has only the shipped versions to activate."""
    shipped = {path.name for path in (REPO_ROOT / "model_store" / "versions").iterdir() if path.is_dir()}
    activated = [
        (document, arguments[arguments.index("--activate") + 1])
        for document, arguments in COMMANDS
        if arguments[0] == "models" and "--activate" in arguments
    ]
    assert activated and shipped
    assert [(document, version) for document, version in activated if version not in shipped] == []


def test_a_misspelt_flag_is_caught():
    assert parses(["bench", "quality", "--local-search-budgett", "1"]) is not None
    assert parses(["serve", "--port", "8000"]) is None


@pytest.mark.parametrize("name", bench_names())
def test_every_benchmark_has_a_section_with_its_command_and_result_file(name):
    headings = re.findall(r"^## .*$", BENCHMARKS, re.M)
    assert any(f"`lognn bench {name}`" in heading for heading in headings), f"no section names lognn bench {name}"
    assert f"`benchmarks/results/{name}.json`" in BENCHMARKS
    assert re.search(rf"^    lognn bench {re.escape(name)}\b", BENCHMARKS, re.M), f"no command line for {name}"
