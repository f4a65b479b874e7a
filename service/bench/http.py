"""``lognn bench http``: /allocate latency on loopback, beside a minimal FastAPI endpoint.

Both servers run as uvicorn subprocesses on free 127.0.0.1 ports with the same settings;
one client sends the same dense N=90, M=30 body to each, interleaved in rounds so drift
on a shared machine hits both alike. The baseline endpoint parses the same payload into
a pydantic model and answers a few bytes, which is the floor any FastAPI service pays
for HTTP and JSON. A second phase measures /allocate while a fine-tune job trains.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

from pydantic import BaseModel


class _User(BaseModel):
    id: str
    task_size: float


class _Server(BaseModel):
    id: str
    cpu: float


class _Payload(BaseModel):
    users: list[_User]
    servers: list[_Server]
    channel_gains: list[list[float]]
    solver: str = "lognn"


# Seconds the fine-tune trains alone, to compare its speed with and without /allocate traffic.
IDLE_TRAINING_S = 3.0


def baseline_app():
    """The minimal endpoint: parse the /allocate body into pydantic models, answer its size."""
    from fastapi import FastAPI

    app = FastAPI()

    @app.post("/allocate")
    async def allocate(payload: _Payload) -> dict:
        return {"users": len(payload.users), "servers": len(payload.servers)}

    @app.get("/healthz")
    async def healthz() -> dict:
        return {"status": "ok"}

    return app


def register(kinds) -> None:
    parser = kinds.add_parser(
        "http", help="/allocate latency vs a minimal FastAPI endpoint, idle and while fine-tuning"
    )
    parser.add_argument("--users", type=int, default=90, help="users N of the measured cell")
    parser.add_argument("--servers", type=int, default=30, help="servers M of the measured cell")
    parser.add_argument("--requests", type=int, default=400, help="measured requests per server (bounded)")
    parser.add_argument("--rounds", type=int, default=8, help="interleaved rounds the requests are split into")
    parser.add_argument("--finetune-requests", type=int, default=600, help="requests measured while fine-tuning")
    parser.add_argument("--model-store", type=Path, default=None, help="store to copy (default: the shipped one)")
    parser.add_argument("--json-out", type=Path, help="also write the results as JSON here")
    parser.set_defaults(handler=run)


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


@contextmanager
def _server(command: list[str], port: int, env: dict[str, str], ready_path: str):
    import httpx

    process = subprocess.Popen(command, env={**os.environ, **env}, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 120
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
        process.wait(20)


def _payload(users: int, servers: int) -> bytes:
    import torch

    from service.core.data import paper_scenario

    scenario = paper_scenario(users, servers, torch.Generator().manual_seed(1234))
    return json.dumps(
        {
            "users": [{"id": f"u{i}", "task_size": d} for i, d in enumerate(scenario.task_size.tolist())],
            "servers": [{"id": f"s{j}", "cpu": f} for j, f in enumerate(scenario.cpu.tolist())],
            "channel_gains": scenario.gain.tolist(),
        }
    ).encode()


def _timed_posts(client, body: bytes, count: int, inference: list[float] | None = None) -> list[float]:
    headers = {"Content-Type": "application/json"}
    times = []
    for _ in range(count):
        started = time.perf_counter()
        response = client.post("/allocate", content=body, headers=headers)
        times.append(time.perf_counter() - started)
        if response.status_code != 200:
            raise RuntimeError(f"/allocate answered {response.status_code}: {response.text[:300]}")
        if inference is not None:
            inference.append(response.json()["inference_ms"])
    return times


def _summary(times: list[float]) -> dict:
    ordered = sorted(times)
    return {
        "n": len(ordered),
        "p50_ms": statistics.median(ordered) * 1000,
        "p99_ms": ordered[min(len(ordered) - 1, int(0.99 * len(ordered)))] * 1000,
        "mean_ms": statistics.fmean(ordered) * 1000,
    }


def _store_copy(source: Path | None) -> Path:
    from model_store import DEFAULT_ROOT
    from service.storage import open_store

    shipped = open_store(source or DEFAULT_ROOT)
    if not shipped.version_ids():
        raise SystemExit(f"no model version under {shipped.root}; train one first (docs/BENCHMARKS.md)")
    root = Path(tempfile.mkdtemp(prefix="lognn-bench-http-"))
    shutil.copytree(shipped.versions_dir, root / "versions", ignore=shutil.ignore_patterns(".tmp-*"))
    (root / "ACTIVE").write_text(f"{shipped.active_version() or shipped.version_ids()[-1]}\n")
    return root


def _during_finetune(client, body: bytes, count: int, scenarios: list[dict]) -> tuple[list[float], dict]:
    job = client.post("/finetune", json={"scenarios": scenarios, "steps": 5000, "learning_rate": 1e-5}).json()
    url = job["status_url"]
    deadline = time.monotonic() + 120
    while client.get(url).json()["progress"]["step"] < 2:
        if time.monotonic() > deadline:
            raise TimeoutError("the fine-tune job did not start training")
        time.sleep(0.1)
    alone = client.get(url).json()["progress"]["step"]
    time.sleep(IDLE_TRAINING_S)
    alone = (client.get(url).json()["progress"]["step"] - alone) / IDLE_TRAINING_S
    first_step, started = client.get(url).json()["progress"]["step"], time.perf_counter()
    times = _timed_posts(client, body, count)
    record, elapsed = client.get(url).json(), time.perf_counter() - started
    client.delete(url)
    if record["status"] != "running":
        raise RuntimeError(f"the fine-tune job stopped during the measurement: {record['status']}")
    steps = record["progress"]["step"] - first_step
    return times, {
        "training_steps_during": steps,
        "seconds": elapsed,
        "steps_per_s": steps / elapsed,
        "steps_per_s_without_traffic": alone,
    }


def run(args: argparse.Namespace) -> int:
    import httpx
    import torch

    from service.core.data import paper_scenario

    body = _payload(args.users, args.servers)
    store = _store_copy(args.model_store)
    ours_port, base_port = _free_port(), _free_port()
    env = {
        "LOGNN_MODEL_STORE": str(store),
        "LOGNN_PORT": str(ours_port),
        "LOGNN_HOST": "127.0.0.1",
        "LOGNN_LOG_LEVEL": "warning",
    }
    ours_cmd = [sys.executable, "-m", "service.cli", "serve"]
    base_cmd = [
        sys.executable,
        "-m",
        "uvicorn",
        "--factory",
        "service.bench.http:baseline_app",
        "--host",
        "127.0.0.1",
        "--port",
        str(base_port),
        "--no-access-log",
        "--log-level",
        "warning",
    ]
    per_round = max(1, args.requests // args.rounds)
    generator = torch.Generator().manual_seed(99)
    scenarios = []
    for _ in range(8):
        scenario = paper_scenario(args.users, args.servers, generator)
        scenarios.append(
            {
                "users": [{"id": f"u{i}", "task_size": d} for i, d in enumerate(scenario.task_size.tolist())],
                "servers": [{"id": f"s{j}", "cpu": f} for j, f in enumerate(scenario.cpu.tolist())],
                "channel_gains": scenario.gain.tolist(),
            }
        )
    try:
        with (
            _server(ours_cmd, ours_port, env, "/readyz") as ours_url,
            _server(base_cmd, base_port, {}, "/healthz") as base_url,
            httpx.Client(base_url=ours_url, timeout=60) as ours,
            httpx.Client(base_url=base_url, timeout=60) as base,
        ):
            _timed_posts(ours, body, 30)
            _timed_posts(base, body, 30)
            ours_times, base_times, inference = [], [], []
            for _ in range(args.rounds):
                base_times += _timed_posts(base, body, per_round)
                ours_times += _timed_posts(ours, body, per_round, inference)
            tuning_times, tuning = _during_finetune(ours, body, args.finetune_requests, scenarios)
            idle_after = _timed_posts(ours, body, args.finetune_requests)
    finally:
        shutil.rmtree(store, ignore_errors=True)
    results = {
        "payload": {"users": args.users, "servers": args.servers, "bytes": len(body)},
        "baseline": _summary(base_times),
        "allocate": _summary(ours_times),
        "allocate_inference_ms_p50": statistics.median(inference),
        "allocate_during_finetune": {**_summary(tuning_times), **tuning},
        "allocate_idle_after_finetune": _summary(idle_after),
        "torch": torch.__version__,
        "cpus": os.cpu_count(),
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
    }
    results["ratio_p50_vs_baseline"] = results["allocate"]["p50_ms"] / results["baseline"]["p50_ms"]
    results["ratio_p50_finetune_vs_idle"] = (
        results["allocate_during_finetune"]["p50_ms"] / results["allocate"]["p50_ms"]
    )
    _print(results)
    if args.json_out is not None:
        args.json_out.write_text(json.dumps(results, indent=2))
    return 0


def _print(results: dict) -> None:
    rows = [
        ("minimal FastAPI endpoint (parse only)", results["baseline"]),
        ("POST /allocate, idle", results["allocate"]),
        ("POST /allocate, during a fine-tune", results["allocate_during_finetune"]),
        ("POST /allocate, idle again", results["allocate_idle_after_finetune"]),
    ]
    payload = results["payload"]
    print(
        f"dense POST at N={payload['users']}, M={payload['servers']} ({payload['bytes']} bytes), one client, loopback"
    )
    print(f"{'endpoint':<40} {'n':>5} {'p50 ms':>8} {'p99 ms':>8} {'mean ms':>8}")
    for name, row in rows:
        print(f"{name:<40} {row['n']:>5} {row['p50_ms']:>8.2f} {row['p99_ms']:>8.2f} {row['mean_ms']:>8.2f}")
    print(f"/allocate solver time (inference_ms) p50: {results['allocate_inference_ms_p50']:.2f} ms")
    print(f"p50 ratio /allocate : baseline = {results['ratio_p50_vs_baseline']:.2f} (target <= 1.5)")
    tuning = results["allocate_during_finetune"]
    print(
        f"the fine-tune ran {tuning['training_steps_during']} steps ({tuning['steps_per_s']:.2f}/s) during "
        f"that measurement, {tuning['steps_per_s_without_traffic']:.2f}/s without traffic"
    )
    print(f"p50 ratio during fine-tune : idle = {results['ratio_p50_finetune_vs_idle']:.2f} (target <= 1.2)")
