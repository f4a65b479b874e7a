"""The client as its own distribution (clients/pyproject.toml): it builds into a wheel of the
client package alone, needs only httpx and pydantic, and neither it nor the ``lognn`` commands
it shares with the service load torch or the benchmarks."""

from __future__ import annotations

import argparse
import json
import shutil
import socket
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

from clients import cli as client_cli
from clients.help import DefaultOnceFormatter
from tests.conftest import REPO_ROOT

CLIENT_PROJECT = tomllib.loads((REPO_ROOT / "clients" / "pyproject.toml").read_text())["project"]
SERVICE_PROJECT = tomllib.loads((REPO_ROOT / "pyproject.toml").read_text())["project"]
# Loaded by the service, never by the client: any attempt to import one fails the child.
HEAVY = ("torch", "numba", "numpy", "matplotlib", "fastapi", "uvicorn", "benchmarks", "model_store")
# Runs a child's code with the heavy packages made unimportable; prints, at exit, which it tried.
REFUSE_HEAVY = f"""
import atexit, importlib.abc, json, sys
tried = []
class RefuseHeavy(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in {HEAVY!r}:
            tried.append(name)
            raise ModuleNotFoundError(f"{{name}} is refused in this test")
sys.meta_path.insert(0, RefuseHeavy())
atexit.register(lambda: print("TRIED", json.dumps(tried)))
"""


def test_the_client_needs_httpx_and_pydantic_only_and_shares_the_service_version():
    assert sorted(requirement.split(">")[0] for requirement in CLIENT_PROJECT["dependencies"]) == ["httpx", "pydantic"]
    assert CLIENT_PROJECT["scripts"] == {"lognn": "clients.cli:main"}
    assert CLIENT_PROJECT["version"] == SERVICE_PROJECT["version"]


def test_the_client_console_script_has_the_client_commands_and_shows_defaults():
    parser = client_cli.build_parser()
    [commands] = [action for action in parser._actions if action.dest == "command"]
    assert set(commands.choices) == {"allocate", "finetune", "models", "health", "simulate"}
    # The same formatter as the service's commands: each default shown, once.
    assert all(child.formatter_class is DefaultOnceFormatter for child in commands.choices.values())
    assert issubclass(DefaultOnceFormatter, argparse.ArgumentDefaultsHelpFormatter)


def closed_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


@pytest.mark.live  # each case runs a python child
@pytest.mark.parametrize(
    "code, exit_code",
    [
        ("import clients, clients.cli, clients.simulate", 0),
        ("from clients.cli import main; sys.exit(main(['--version']))", 0),
        ("from service.cli import main; sys.exit(main(['--version']))", 0),
        ("from clients.cli import main; sys.exit(main(['health', '--url', URL, '--retries', '0']))", 1),
        ("from service.cli import main; sys.exit(main(['health', '--url', URL, '--retries', '0']))", 1),
        ("from service.cli import main; sys.exit(main(['models', '--help']))", 0),
    ],
)
def test_the_client_and_its_commands_run_with_torch_and_the_benchmarks_unimportable(code, exit_code):
    script = REFUSE_HEAVY + f"URL = 'http://127.0.0.1:{closed_port()}'\n" + code
    done = subprocess.run([sys.executable, "-c", script], cwd=REPO_ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == exit_code, done.stderr
    tried = json.loads(done.stdout.rsplit("TRIED ", 1)[1])
    assert tried == []
    if exit_code == 1:  # the health check got as far as the network
        assert "Connection refused" in done.stderr


@pytest.mark.slow
@pytest.mark.live  # runs pip
def test_the_client_distribution_builds_a_wheel_of_the_client_package_alone(tmp_path):
    source = tmp_path / "clients"  # a copy, so the build leaves nothing in the checkout
    shutil.copytree(REPO_ROOT / "clients", source, ignore=shutil.ignore_patterns("__pycache__", "build", "*.egg-info"))
    done = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", str(source), "-w", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr
    [wheel] = tmp_path.glob("lognn_client-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    modules = sorted(name for name in names if ".dist-info/" not in name)
    assert modules == sorted(f"clients/{path.name}" for path in _package_files())
    metadata = zipfile.ZipFile(wheel).read(next(name for name in names if name.endswith("METADATA"))).decode()
    requirements = [line for line in metadata.splitlines() if line.startswith("Requires-Dist:")]
    assert [line for line in requirements if "extra ==" not in line] == [
        "Requires-Dist: httpx<1,>=0.27",
        "Requires-Dist: pydantic<3,>=2.6",
    ]


def _package_files() -> list[Path]:
    return [path for path in (REPO_ROOT / "clients").iterdir() if path.suffix == ".py" or path.name == "py.typed"]
