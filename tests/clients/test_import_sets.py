"""``lognn --version`` and ``lognn health`` import only what they need: no pydantic model, no
benchmarks, no torch, and (for --version) not even httpx. Their speed (docs/BENCHMARKS.md,
"Client commands") comes from what they do not import, so the test is on the import set,
which cannot be flaky the way a timing is."""

from __future__ import annotations

import json
import socket
import subprocess
import sys

import pytest

from tests.conftest import REPO_ROOT

# Runs a ``lognn`` command line in a fresh interpreter and prints the modules it imported.
PROBE = """
import json, sys
from {module} import main
try:
    code = main({argv!r})
except SystemExit as done:
    code = done.code
print("MODULES", json.dumps(sorted(name for name, loaded in sys.modules.items() if loaded is not None)))
"""
# Never imported by either command: the service, the models, the benchmarks, the numerics.
HEAVY = ("torch", "numba", "numpy", "fastapi", "uvicorn", "benchmarks", "model_store", "pydantic", "pydantic_core")
NEVER = ("clients.models", "clients.health", "clients.mec_cell", "service.api", "service.serving", "asyncio")


def closed_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def imported(module: str, argv: list[str]) -> set[str]:
    done = subprocess.run(
        [sys.executable, "-c", PROBE.format(module=module, argv=argv)],
        cwd=REPO_ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert "MODULES " in done.stdout, done.stderr
    return set(json.loads(done.stdout.rsplit("MODULES ", 1)[1]))


def unwanted(modules: set[str], names: tuple[str, ...]) -> list[str]:
    return sorted(name for name in modules if name.split(".")[0] in names or name.startswith(NEVER))


@pytest.mark.live  # python children
@pytest.mark.parametrize("module", ["service.cli", "clients.cli"])
def test_version_imports_no_client_no_models_no_benchmarks(module):
    modules = imported(module, ["--version"])
    assert unwanted(modules, (*HEAVY, "httpx", "httpcore")) == []
    assert "clients.client" not in modules


@pytest.mark.live  # python children
@pytest.mark.parametrize("module", ["service.cli", "clients.cli"])
def test_health_imports_httpx_but_no_pydantic_and_no_plugin_scan(module):
    modules = imported(module, ["health", "--url", f"http://127.0.0.1:{closed_port()}", "--retries", "0"])
    assert "httpx" in modules  # it did reach the network code
    assert unwanted(modules, HEAVY) == []
    # httpx's own command line (click, rich) and the entry-point scan are not loaded either.
    assert "httpx._main" not in modules and "click" not in modules and "rich" not in modules
    assert "importlib.metadata" not in modules


def test_the_package_exports_stay_whole_and_lazy():
    import clients

    assert sorted(clients._HOMES) == sorted(clients.__all__)
    for name in clients.__all__:
        assert getattr(clients, name).__name__ == name
    assert set(clients.__all__) <= set(dir(clients))
