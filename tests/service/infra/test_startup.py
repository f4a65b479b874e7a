"""Start-up: the collector paused by ``lognn serve`` runs again once the model is warmed up,
and the server's app imports neither lognn-refine's compiled search (the solver processes
do) nor the training checkpoints, the benchmarks or the client."""

from __future__ import annotations

import gc
import subprocess
import sys
import time

import pytest
from fastapi.testclient import TestClient

from service.api.app import create_app
from service.infra import startup
from service.infra.settings import Settings
from tests.conftest import REPO_ROOT


@pytest.fixture
def collector():
    was = gc.isenabled()
    yield
    startup._paused = False
    gc.unfreeze()
    (gc.enable if was else gc.disable)()


def test_pause_then_resume_freezes_and_reenables(collector):
    gc.enable()
    startup.pause()
    assert not gc.isenabled()
    startup.resume()
    assert gc.isenabled() and gc.get_freeze_count() > 0
    startup.resume()  # a second resume, or one without a pause, changes nothing
    assert gc.isenabled()


def test_a_collector_that_was_off_stays_off(collector):
    gc.disable()
    startup.pause()
    startup.resume()
    assert not gc.isenabled()


def test_the_lifespan_resumes_the_collector_once_the_model_is_ready(collector, tmp_path):
    gc.enable()
    startup.pause()
    settings = Settings(model_store=tmp_path / "empty", warmup_sizes=[(6, 2)])
    with TestClient(create_app(settings)) as client:
        deadline = time.monotonic() + 60
        while not gc.isenabled() and time.monotonic() < deadline:
            time.sleep(0.01)
        assert gc.isenabled()
        assert client.get("/healthz").status_code == 200


@pytest.mark.live  # a fresh interpreter
def test_the_app_imports_no_compiled_search_no_checkpoints_no_client():
    script = (
        "import sys, service.api.app\n"
        "print(sorted(m for m in sys.modules if m.startswith(('service.solvers.compiled_search', "
        "'service.infra.checkpoints', 'benchmarks', 'clients.models', 'clients.client'))))"
    )
    done = subprocess.run([sys.executable, "-c", script], cwd=REPO_ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip().splitlines()[-1] == "[]"
