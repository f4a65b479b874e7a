"""One in-process app per test module for the reliability suite (its requests go through the
whole ASGI stack, middleware and error handlers included), and the checks every answer gets."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

from fastapi.testclient import TestClient

from service.api.app import create_app
from service.infra.settings import Settings
from tests.conftest import REPO_ROOT, TEST_SETTINGS, LiveService, fill_store, free_port
from tests.service.api.conftest import wait_ready

from .soundness import field_exists, judge


def start_app(tmp_path_factory, **overrides) -> TestClient:
    """A ready TestClient on a private copy of the shipped store (or on ``model_store`` when
    given); the caller closes it."""
    if "model_store" not in overrides:
        overrides["model_store"] = tmp_path_factory.mktemp("reliability") / "model_store"
        fill_store(overrides["model_store"])
    # Solver processes start at first use: most of these tests never call an iterative solver.
    values = {"warmup_sizes": [(6, 2)], "solver_prestart": False, **overrides}
    client = TestClient(create_app(Settings(**values)))
    client.__enter__()
    wait_ready(client)
    return client


def start_live(store_root: Path, log_path: Path, env: dict[str, str], ready_timeout_s: float = 60) -> LiveService:
    """``lognn serve`` on a free loopback port (for a module-scoped fixture; the caller stops it)."""
    port = free_port()
    environment = {
        **os.environ,
        **TEST_SETTINGS,
        "LOGNN_MODEL_STORE": str(store_root),
        "LOGNN_HOST": "127.0.0.1",
        "LOGNN_PORT": str(port),
        **env,
        "PYTHONPATH": os.pathsep.join(filter(None, [str(REPO_ROOT), os.environ.get("PYTHONPATH")])),
    }
    with log_path.open("wb") as log_file:
        process = subprocess.Popen(
            [sys.executable, "-m", "service.cli", "serve"],
            cwd=REPO_ROOT,
            env=environment,
            stdout=log_file,
            stderr=subprocess.STDOUT,
        )
    service = LiveService(f"http://127.0.0.1:{port}", process, log_path)
    try:
        service.wait_ready(ready_timeout_s)
    except Exception:
        service.stop()
        raise
    return service


def dead_pid() -> int:
    """A pid that no process has: one past the kernel's largest, so none can hold it (and no
    child need be started and reaped to find one)."""
    return int(Path("/proc/sys/kernel/pid_max").read_text()) + 1


def field_pattern(expected: str) -> re.Pattern:
    """``users[*].task_size`` → a pattern where ``*`` is any index."""
    return re.compile(re.escape(expected).replace(r"\*", r"\d+") + "$")


def check_allocate_answer(body: dict, status: int, answer: dict, prefix: str = "") -> str | None:
    """The verdict on one /allocate answer: None when it is a sound 200 or a 422 whose details name
    only real fields of the body; else what is wrong. Any 5xx or other status is wrong. ``prefix``
    is the cell's place in a batch (``cells[2].``), which every named field must start with."""
    if status == 200:
        problems = judge(body, answer)
        return "; ".join(problems) if problems else None
    if status != 422:
        return f"status {status}: {answer}"
    error = answer.get("error", {})
    # details may be [] (the whole body at fault), but an entry always names a field
    fields = [detail.get("field") for detail in error.get("details", [])]
    if not error.get("message") or None in fields:
        return f"a 422 without a message, or with a detail naming no field: {answer}"
    # In a batch a cell that is not an object at all is named as itself (``cells[2]``).
    cell = prefix.removesuffix(".")
    unknown = [
        field
        for field in fields
        if not (
            (prefix and field == cell) or (field.startswith(prefix) and field_exists(body, field.removeprefix(prefix)))
        )
    ]
    return f"a 422 naming fields not in the body: {unknown}" if unknown else None
