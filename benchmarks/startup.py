"""``lognn bench startup``: how long a server takes to answer and to be ready, and the memory of
each of its processes, beside the floor's.

The figures that size a pod (deploy/k8s, docs/DEPLOY.md): the seconds from starting ``lognn
serve`` to the first 200 from ``/healthz`` (what the startup and liveness probes see) and from
``/readyz`` (the readiness probe: the active version loaded and warmed up), then the PSS of the
server process and of every process under it. RSS counts shared pages in every process; PSS
splits them among the processes that share them, so the PSS total is what the pod's memory
cgroup comes close to. The floor is the minimal FastAPI app of :mod:`benchmarks.floor`, started
with uvicorn the same way in the same run (floor first, then the service, in each round), so
a busy machine slows both alike. Each service run uses a private copy of the shipped store and
the default settings but for the loopback address and a free port. Results go to stdout as
markdown.
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from benchmarks.harness import add_results_option, write_results
from benchmarks.servers import floor_command, free_port, store_copy

POLL_S = 0.05
SERVICE = "lognn serve"
FLOOR = "floor"


@dataclass(frozen=True)
class Process:
    """One process of a server: what it runs and its memory in MB."""

    role: str
    pss_mb: float
    rss_mb: float


@dataclass(frozen=True)
class Start:
    """One server started and timed: ``server`` is ``lognn serve`` or ``floor``."""

    server: str
    healthz_s: float
    readyz_s: float
    processes: list[Process]

    @property
    def total_pss_mb(self) -> float:
        return sum(process.pss_mb for process in self.processes)


def register(kinds: argparse._SubParsersAction) -> None:
    parser = kinds.add_parser(
        "startup", help="seconds to /healthz and /readyz and each process's memory, beside a minimal FastAPI app"
    )
    parser.add_argument("--runs", type=int, default=1, help="rounds, each starting the floor and then the service")
    parser.add_argument("--model-store", type=Path, help="store to copy (default: the shipped one)")
    parser.add_argument("--timeout", type=float, default=300.0, help="seconds a server may take to be ready")
    parser.add_argument(
        "--settle",
        type=float,
        default=3.0,
        help="seconds after /readyz before the memory is read (for processes "
        "started in the background, as with LOGNN_SOLVER_PRESTART=true)",
    )
    add_results_option(parser, "startup")
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    starts = []
    for number in range(args.runs):
        print(f"round {number + 1} of {args.runs}", file=sys.stderr)
        starts.append(measure_floor(args.timeout, args.settle))
        starts.append(measure_service(args.model_store, args.timeout, args.settle))
    print(table(starts))
    print(ratios(starts))
    write_results(
        args,
        {
            "starts": [{**asdict(start), "total_pss_mb": start.total_pss_mb} for start in starts],
            "ratios": ratio_figures(starts),
        },
    )
    return 0


def measure_service(source: Path | None, timeout: float, settle: float) -> Start:
    """Start ``lognn serve`` over a copy of ``source`` and time it; the server is stopped after."""
    store = store_copy(source)
    port = free_port()
    env = {"LOGNN_MODEL_STORE": str(store), "LOGNN_HOST": "127.0.0.1", "LOGNN_PORT": str(port)}
    try:
        return measure(SERVICE, [sys.executable, "-m", "service.cli", "serve"], port, env, timeout, settle)
    finally:
        shutil.rmtree(store, ignore_errors=True)


def measure_floor(timeout: float, settle: float) -> Start:
    port = free_port()
    return measure(FLOOR, floor_command(port), port, {}, timeout, settle)


def measure(server: str, command: list[str], port: int, env: dict[str, str], timeout: float, settle: float) -> Start:
    """Run ``command``, time its /healthz and /readyz and read its processes' memory; then stop it."""
    began = time.monotonic()
    process = subprocess.Popen(command, env={**os.environ, **env}, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        healthz = wait_for(f"http://127.0.0.1:{port}/healthz", process, began + timeout) - began
        readyz = wait_for(f"http://127.0.0.1:{port}/readyz", process, began + timeout) - began
        time.sleep(settle)
        processes = [Process("server", *memory_mb(process.pid))]
        processes += [Process(role_of(pid), *memory_mb(pid)) for pid in descendants(process.pid)]
        return Start(server, healthz, readyz, processes)
    finally:
        stop(process)


def stop(process: subprocess.Popen) -> None:
    """SIGTERM, then SIGKILL for a server still shutting down after a minute (one that waits
    for its solver processes' warm-ups on a loaded machine), so no run leaves one behind."""
    process.terminate()
    try:
        process.wait(60)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait()


def wait_for(url: str, process: subprocess.Popen, deadline: float) -> float:
    """The monotonic time at which ``url`` first answered 200."""
    import httpx

    with httpx.Client(timeout=2) as client:
        while time.monotonic() < deadline:
            if process.poll() is not None:
                raise RuntimeError(f"the server exited with {process.returncode}")
            try:
                if client.get(url).status_code == 200:
                    return time.monotonic()
            except httpx.TransportError:
                pass
            time.sleep(POLL_S)
    raise TimeoutError(f"{url} did not answer 200 in time")


def descendants(pid: int) -> list[int]:
    """Every process under ``pid`` (Linux: /proc/<pid>/task/<tid>/children)."""
    found: list[int] = []
    pending = [pid]
    while pending:
        parent = pending.pop()
        for task in Path(f"/proc/{parent}/task").glob("*"):
            try:
                children = [int(child) for child in (task / "children").read_text().split()]
            except OSError:
                continue
            found.extend(children)
            pending.extend(children)
    return found


def role_of(pid: int) -> str:
    """What a process under a server runs, from its command line."""
    try:
        command = Path(f"/proc/{pid}/cmdline").read_text().replace("\0", " ")
    except OSError:
        return "gone"
    if "resource_tracker" in command:
        return "resource tracker"
    if "spawn_main" in command:
        return "spawned process"  # the solver processes and fine-tune jobs
    return command.split()[-1] if command.strip() else "unknown"


def memory_mb(pid: int) -> tuple[float, float]:
    """The PSS and RSS of a process in MB (0 when it has gone)."""
    return memory_kb(pid, "/smaps_rollup", "Pss:") / 1024, memory_kb(pid, "/status", "VmRSS:") / 1024


def memory_kb(pid: int, file: str, field: str) -> int:
    """A kB figure of /proc/<pid><file> (0 when the process has gone)."""
    try:
        text = Path(f"/proc/{pid}{file}").read_text()
    except OSError:
        return 0
    for line in text.splitlines():
        if line.startswith(field):
            return int(line.split()[1])
    return 0


def table(starts: list[Start]) -> str:
    rows = [
        "| round | server | /healthz s | /readyz s | processes: PSS MB each | total PSS MB |",
        "|---|---|---|---|---|---|",
    ]
    for index, start in enumerate(starts):
        each = ", ".join(f"{process.role} {process.pss_mb:.0f}" for process in start.processes)
        rows.append(
            f"| {index // 2 + 1} | {start.server} | {start.healthz_s:.2f} | {start.readyz_s:.2f} | {each} | "
            f"{start.total_pss_mb:.0f} |"
        )
    return "\n".join(rows)


def ratio_figures(starts: list[Start]) -> dict[str, float]:
    """The service's medians over the floor's: seconds to /healthz and /readyz, total PSS."""

    def median(server: str, figure: str) -> float:
        return statistics.median(getattr(start, figure) for start in starts if start.server == server)

    return {
        figure: median(SERVICE, figure) / median(FLOOR, figure) for figure in ("healthz_s", "readyz_s", "total_pss_mb")
    }


def ratios(starts: list[Start]) -> str:
    figures = ratio_figures(starts)
    return (
        f"\nlognn serve / floor (medians): /healthz {figures['healthz_s']:.1f}x, /readyz {figures['readyz_s']:.1f}x, "
        f"total PSS {figures['total_pss_mb']:.1f}x"
    )
