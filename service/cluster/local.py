"""A cluster on one machine: N serving replicas, one trainer and round-robin balancers, all
child processes on free loopback ports over one store (``lognn replicas``, the replica
benchmark and the multi-process tests)."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import IO

import httpx

START_TIMEOUT_S = 240.0
STOP_TIMEOUT_S = 20.0


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


class LocalCluster:
    """Starts and stops the processes; ``env`` (LOGNN_* and others) goes to every child, and
    each child's output goes to ``log_dir/<name>.log`` (or to this process's output)."""

    def __init__(self, store: Path, env: dict[str, str] | None = None, log_dir: Path | None = None) -> None:
        self.store = Path(store)
        self.env = {**os.environ, "LOGNN_MODEL_STORE": str(self.store), **(env or {})}
        self.log_dir = log_dir
        self.replicas: list[str] = []
        self.processes: dict[str, subprocess.Popen] = {}
        self._logs: list[IO[bytes]] = []

    # -- starting ---------------------------------------------------------------------------

    def _spawn(self, name: str, command: list[str], env: dict[str, str] | None = None) -> subprocess.Popen:
        output: IO[bytes] | None = None
        if self.log_dir is not None:
            self.log_dir.mkdir(parents=True, exist_ok=True)
            output = (self.log_dir / f"{name}.log").open("ab")
            self._logs.append(output)
        # Each child leads its own process group, so a kill reaches its own children too (a
        # trainer's fine-tune process); Ctrl-C reaches only this process, which stops them in order.
        process = subprocess.Popen(
            command,
            env={**self.env, **(env or {})},
            stdout=output,
            stderr=subprocess.STDOUT if output else None,
            start_new_session=True,
        )
        self.processes[name] = process
        return process

    def start_trainer(self, name: str = "trainer", env: dict[str, str] | None = None) -> subprocess.Popen:
        return self._spawn(name, [sys.executable, "-m", "service.cli", "trainer"], env)

    def add_replicas(self, count: int) -> list[str]:
        """Start ``count`` more replicas (role replica) and wait until each answers /readyz."""
        started: list[str] = []
        for _ in range(count):
            index = len(self.replicas) + len(started)
            port = free_port()
            env = {
                "LOGNN_ROLE": "replica",
                "LOGNN_HOST": "127.0.0.1",
                "LOGNN_PORT": str(port),
                "LOGNN_REPLICA_ID": f"replica-{index}",
            }
            self._spawn(f"replica-{index}", [sys.executable, "-m", "service.cli", "serve"], env)
            started.append(f"http://127.0.0.1:{port}")
        for index, url in enumerate(started, start=len(self.replicas)):
            self._wait_ready(f"replica-{index}", url)
        self.replicas.extend(started)
        return started

    def start_balancer(self, backends: list[str] | None = None, port: int | None = None) -> str:
        """A round-robin balancer over ``backends`` (default: every replica); returns its URL."""
        port = port or free_port()
        name = f"balancer-{port}"
        command = [sys.executable, "-m", "service.commands.balancer", "--port", str(port), *(backends or self.replicas)]
        self._spawn(name, command)
        deadline = time.monotonic() + START_TIMEOUT_S
        while True:
            self._check_alive(name)
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                return f"http://127.0.0.1:{port}"
            except OSError:
                if time.monotonic() > deadline:
                    raise TimeoutError(f"{name} did not start listening") from None
                time.sleep(0.05)

    def _check_alive(self, name: str) -> None:
        process = self.processes[name]
        if process.poll() is not None:
            where = f"; see {self.log_dir / f'{name}.log'}" if self.log_dir else ""
            raise RuntimeError(f"{name} exited with code {process.returncode}{where}")

    def _wait_ready(self, name: str, url: str) -> None:
        deadline = time.monotonic() + START_TIMEOUT_S
        with httpx.Client(base_url=url, timeout=2) as client:
            while True:
                self._check_alive(name)
                try:
                    if client.get("/readyz").status_code == 200:
                        return
                except httpx.TransportError:
                    pass
                if time.monotonic() > deadline:
                    raise TimeoutError(f"{name} at {url} not ready after {START_TIMEOUT_S:g} s")
                time.sleep(0.1)

    # -- stopping ---------------------------------------------------------------------------

    def kill(self, name: str) -> None:
        """SIGKILL one child and its process group (crash tests: a trainer and its fine-tune)."""
        process = self.processes.pop(name)
        os.killpg(process.pid, signal.SIGKILL)
        process.wait()

    def stop(self) -> None:
        """SIGTERM every child (they shut down gracefully), SIGKILL any still alive after a grace."""
        for process in self.processes.values():
            if process.poll() is None:
                process.terminate()
        deadline = time.monotonic() + STOP_TIMEOUT_S
        for process in self.processes.values():
            try:
                process.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
        self.processes.clear()
        for log in self._logs:
            log.close()
        self._logs.clear()

    def __enter__(self) -> LocalCluster:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
