"""Processes that never run the model do not import torch: the replicas' supervisor and its
balancer, the settings and store they read, and the benchmarks' floor server."""

import subprocess
import sys

import pytest

from tests.conftest import REPO_ROOT

TORCH_FREE = (
    "service.commands.replicas",
    "service.cluster.local",
    "service.commands.balancer",
    "service.infra.settings",
    "model_store",
    "service.api.schemas",
    "benchmarks.floor",
)


@pytest.mark.live  # a fresh interpreter: this one has torch already
def test_these_modules_import_without_torch():
    script = (
        f"import sys\nfor name in {TORCH_FREE!r}:\n    __import__(name)\n"
        "from service.infra.settings import Settings\nSettings().model_store\n"
        "print(sorted(name for name in sys.modules if name.split('.')[0] in ('torch', 'numba')))"
    )
    result = subprocess.run([sys.executable, "-c", script], cwd=REPO_ROOT, capture_output=True, text=True, check=True)
    assert result.stdout.strip() == "[]"
