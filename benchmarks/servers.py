"""Real servers for the HTTP benchmarks: the service and a minimal FastAPI floor, as uvicorn
subprocesses on free loopback ports, each over a private copy of a model store."""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import AbstractContextManager, contextmanager
from pathlib import Path


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


@contextmanager
def running(
    command: list[str], port: int, env: dict[str, str], ready_path: str, cwd: Path | None = None
) -> Iterator[str]:
    """Run ``command`` (in ``cwd``, default this directory) until the block ends; yields its
    base URL once ``ready_path`` answers 200."""
    import httpx

    process = subprocess.Popen(
        command, env={**os.environ, **env}, cwd=cwd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    try:
        deadline = time.monotonic() + 180
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=2) as client:
            while True:
                if process.poll() is not None:
                    raise RuntimeError(f"{command} exited with {process.returncode}")
                try:
                    if client.get(ready_path).status_code == 200:
                        break
                except httpx.TransportError:
                    pass
                if time.monotonic() > deadline:
                    raise TimeoutError(f"{command} not ready")
                time.sleep(0.1)
        yield f"http://127.0.0.1:{port}"
    finally:
        process.terminate()
        process.wait(30)


def store_copy(source: Path | None) -> Path:
    """A temporary store holding the versions of ``source`` (default: the shipped store) and
    its reference set, so a fine-tune there is gated on the same cells."""
    from model_store import SHIPPED_ROOT
    from service.infra.storage import REFERENCE_FILE, open_store

    shipped = open_store(source or SHIPPED_ROOT)
    if not shipped.version_ids():
        raise SystemExit(f"no model version under {shipped.root}; train one first (docs/BENCHMARKS.md)")
    root = Path(tempfile.mkdtemp(prefix="lognn-bench-"))
    shutil.copytree(shipped.versions_dir, root / "versions", ignore=shutil.ignore_patterns(".tmp-*"))
    (root / "ACTIVE").write_text(f"{shipped.active_version() or shipped.version_ids()[-1]}\n")
    if (shipped.root / REFERENCE_FILE).is_file():
        shutil.copy2(shipped.root / REFERENCE_FILE, root / REFERENCE_FILE)
    return root


def service(store: Path, **settings: str) -> AbstractContextManager[str]:
    """``lognn serve`` over ``store`` with the given LOGNN_ settings (names without the prefix)."""
    return service_of(None, store, settings)


@contextmanager
def service_of(source: Path | None, store: Path, settings: dict[str, str]) -> Iterator[str]:
    """:func:`service`, of the source tree ``source`` (a checkout of another commit: Python
    imports the packages of its working directory first), or of this one for None."""
    port = free_port()
    env = {
        "LOGNN_MODEL_STORE": str(store),
        "LOGNN_PORT": str(port),
        "LOGNN_HOST": "127.0.0.1",
        "LOGNN_LOG_LEVEL": "warning",
        **{f"LOGNN_{name.upper()}": value for name, value in settings.items()},
    }
    with running([sys.executable, "-m", "service.cli", "serve"], port, env, "/readyz", cwd=source) as url:
        yield url


def floor_command(port: int) -> list[str]:
    """uvicorn serving :func:`benchmarks.floor.floor_app` on ``port``: one process, no access log."""
    return [
        sys.executable,
        "-m",
        "uvicorn",
        "--factory",
        "benchmarks.floor:floor_app",
        "--host",
        "127.0.0.1",
        "--port",
        str(port),
        "--no-access-log",
        "--log-level",
        "warning",
    ]


@contextmanager
def floor(**env: str) -> Iterator[str]:
    """The minimal FastAPI endpoint of :func:`benchmarks.floor.floor_app`."""
    port = free_port()
    with running(floor_command(port), port, env, "/healthz") as url:
        yield url


def remove_store(root: Path) -> None:
    shutil.rmtree(root, ignore_errors=True)
