"""``lognn bench http``: /allocate latency on loopback, beside a minimal FastAPI endpoint.

Both servers run as uvicorn subprocesses on free 127.0.0.1 ports, the service with its
default settings. The floor (:mod:`benchmarks.floor`, one uvicorn process) parses the same
body with the service's own request model and answers a few bytes: what any FastAPI service
with this contract pays for HTTP and parsing. One client sends each payload (dense 90 x 30,
sparse 400 x 100 with 8 links per user, sparse 3000 x 1000 with 16) to both, interleaved in
rounds so drift on a shared machine hits both alike; the figures are reported beside the
floor's as ratios (p50 over the floor's p50, p99 over the floor's p50). Then:

- throughput: ``--clients`` threads, each with its own connection, post the 90 x 30 body as
  fast as answers come, to the floor and then to the service, in the same rounds;

- isolation: a 6 x 2 lognn request, repeated, while two ``ga`` requests (90 x 30, their 10 s
  budget; the server allows two GA solves at once here) and a ``local-search`` on the
  400 x 100 cell (5 s budget) run in their solver processes;
- a fine-tune: /allocate at 90 x 30 while a fine-tune job trains, then idle again.

The server process's peak RSS and its solver processes' RSS are read from /proc (Linux).
"""

from __future__ import annotations

import argparse
import os
import statistics
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING

from benchmarks import servers
from benchmarks.cells import dense_cell, request_body, request_bytes, sparse_cell
from benchmarks.harness import add_results_option, write_results

if TYPE_CHECKING:
    import httpx

# Seconds the fine-tune trains alone, to compare its speed with and without /allocate traffic.
IDLE_TRAINING_S = 3.0
PAYLOADS = {
    "dense 90x30": lambda: (dense_cell(90, 30), True),
    "sparse 400x100, 8 links/user": lambda: (sparse_cell(400, 100, 8), False),
    "sparse 3000x1000, 16 links/user": lambda: (sparse_cell(3000, 1000, 16), False),
}
# Requests per payload and server, scaled down for the big payloads.
REQUEST_SHARE = {"dense 90x30": 1.0, "sparse 400x100, 8 links/user": 0.5, "sparse 3000x1000, 16 links/user": 0.05}


def register(kinds: argparse._SubParsersAction) -> None:
    parser = kinds.add_parser(
        "http", help="/allocate latency vs a minimal FastAPI endpoint, idle, beside slow solvers and while fine-tuning"
    )
    parser.add_argument("--requests", type=int, default=400, help="measured requests per server at 90 x 30 (bounded)")
    parser.add_argument("--rounds", type=int, default=8, help="interleaved rounds the requests are split into")
    parser.add_argument("--clients", type=int, default=16, help="concurrent clients of the throughput phase")
    parser.add_argument("--throughput-s", type=float, default=3.0, help="seconds per server and round of that phase")
    parser.add_argument("--finetune-requests", type=int, default=400, help="requests measured while fine-tuning")
    parser.add_argument("--model-store", type=Path, default=None, help="store to copy (default: the shipped one)")
    add_results_option(parser, "http")
    parser.set_defaults(handler=run)


def timed_posts(client: httpx.Client, body: bytes, count: int, inference: list[float] | None = None) -> list[float]:
    """Seconds of each of ``count`` /allocate posts of ``body`` (each answer's ``inference_ms``
    into ``inference`` when given); an answer other than 200 raises."""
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


def latency_summary(times: list[float]) -> dict:
    """n, p50, p99 and mean (ms) of ``times`` (seconds)."""
    ordered = sorted(times)
    return {
        "n": len(ordered),
        "p50_ms": statistics.median(ordered) * 1000,
        "p99_ms": ordered[min(len(ordered) - 1, int(0.99 * len(ordered)))] * 1000,
        "mean_ms": statistics.fmean(ordered) * 1000,
    }


def _server_pid(url: str) -> int | None:
    """The process listening on ``url``'s port (Linux /proc)."""
    port = int(url.rsplit(":", 1)[1])
    inode = None
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            fields = line.split()
            if int(fields[1].rsplit(":", 1)[1], 16) == port and fields[3] == "0A":
                inode = fields[9]
    if inode is None:
        return None
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            if any(os.readlink(f"/proc/{pid}/fd/{fd}") == f"socket:[{inode}]" for fd in os.listdir(f"/proc/{pid}/fd")):
                return int(pid)
        except OSError:
            continue
    return None


def _status_mb(pid: int, field: str) -> float | None:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(f"{field}:"):
            return int(line.split()[1]) / 1024
    return None


def _memory_mb(url: str) -> dict:
    """Peak RSS of the server process and the RSS of each of its solver processes, in MB."""
    pid = _server_pid(url)
    if pid is None:
        return {}
    children = []
    for child in filter(str.isdigit, os.listdir("/proc")):
        try:
            stat = Path(f"/proc/{child}/stat").read_text()
            if (
                int(stat.rsplit(")", 1)[1].split()[1]) == pid
                and "spawn_main" in Path(f"/proc/{child}/cmdline").read_text()
            ):
                children.append(round(_status_mb(int(child), "VmRSS") or 0))
        except OSError:
            continue
    return {"server_peak": round(_status_mb(pid, "VmHWM") or 0), "solver_processes": sorted(children)}


def _payload_rows(ours: httpx.Client, base: httpx.Client, args: argparse.Namespace) -> list[dict]:
    rows = []
    for name, make in PAYLOADS.items():
        scenario, dense = make()
        body = request_bytes(scenario, dense)
        count = max(10, int(args.requests * REQUEST_SHARE[name]))
        per_round = max(1, count // args.rounds)
        timed_posts(ours, body, min(10, per_round))
        timed_posts(base, body, min(10, per_round))
        ours_times: list[float] = []
        base_times: list[float] = []
        inference: list[float] = []
        for _ in range(args.rounds):
            base_times += timed_posts(base, body, per_round)
            ours_times += timed_posts(ours, body, per_round, inference)
        floor, allocate = latency_summary(base_times), latency_summary(ours_times)
        row = {
            "payload": name,
            "links": scenario.num_links,
            "bytes": len(body),
            "floor": floor,
            "allocate": allocate,
            "inference_ms_p50": statistics.median(inference),
            "ratio_p50": allocate["p50_ms"] / floor["p50_ms"],
            "ratio_p99_to_floor_p50": allocate["p99_ms"] / floor["p50_ms"],
        }
        rows.append(row)
        print(f"  {name}: {allocate['p50_ms']:.2f} ms vs floor {floor['p50_ms']:.2f} ms", flush=True)
    return rows


def answers_per_s(url: str, body: bytes, clients: int, seconds: float) -> float:
    """Requests per second that ``clients`` threads, one connection each, get answered in ``seconds``."""
    import httpx

    headers = {"Content-Type": "application/json"}
    answered = [0] * clients
    failures: list[str] = []
    start, stop = threading.Barrier(clients + 1), threading.Event()

    def answer(connection: httpx.Client) -> None:
        response = connection.post("/allocate", content=body, headers=headers)
        if response.status_code != 200:
            raise RuntimeError(f"/allocate answered {response.status_code}: {response.text[:300]}")

    def client(index: int) -> None:
        try:
            with httpx.Client(base_url=url, timeout=60) as connection:
                answer(connection)  # opens the connection, and fails before the timed phase
                start.wait()
                while not stop.is_set():
                    answer(connection)
                    answered[index] += 1
        except Exception as error:
            failures.append(str(error))
            start.abort()
            stop.set()

    threads = [threading.Thread(target=client, args=(index,)) for index in range(clients)]
    for thread in threads:
        thread.start()
    try:
        start.wait()
        began = time.perf_counter()
        stop.wait(seconds)
    except threading.BrokenBarrierError:
        pass
    stop.set()
    for thread in threads:
        thread.join()
    if failures:
        raise RuntimeError(f"the throughput phase failed: {failures[0]}")
    return sum(answered) / (time.perf_counter() - began)


def _throughput(ours_url: str, base_url: str, args: argparse.Namespace) -> dict:
    """90 x 30 answers per second at ``args.clients`` concurrent clients, floor and service in turn."""
    body = request_bytes(dense_cell(90, 30), True)
    floor, allocate = [], []
    for _ in range(2):
        floor.append(answers_per_s(base_url, body, args.clients, args.throughput_s))
        allocate.append(answers_per_s(ours_url, body, args.clients, args.throughput_s))
    result = {
        "clients": args.clients,
        "floor_per_s": statistics.median(floor),
        "allocate_per_s": statistics.median(allocate),
    }
    result["ratio"] = result["allocate_per_s"] / result["floor_per_s"]
    print(f"  throughput: {result['allocate_per_s']:.0f}/s vs floor {result['floor_per_s']:.0f}/s", flush=True)
    return result


def _isolation(url: str, count: int) -> dict:
    """6 x 2 lognn latency while two GA solves and a large local search run."""
    import httpx

    ga = request_body(dense_cell(90, 30), True, solver="ga")
    search = request_body(sparse_cell(400, 100, 8), False, solver="local-search", time_budget_ms=5000)
    finished: list[dict] = []

    def slow(body: dict) -> None:
        started = time.perf_counter()
        response = httpx.post(f"{url}/allocate", json=body, timeout=120)
        finished.append(
            {
                "solver": body["solver"],
                "status": response.status_code,
                "seconds": round(time.perf_counter() - started, 2),
                "inference_ms": round(response.json().get("inference_ms", 0.0))
                if response.status_code == 200
                else None,
            }
        )

    threads = [threading.Thread(target=slow, args=(body,)) for body in (ga, ga, search)]
    for thread in threads:
        thread.start()
    time.sleep(1.0)
    small = request_bytes(dense_cell(6, 2), True)
    with httpx.Client(base_url=url, timeout=60) as client:
        times: list[float] = []
        while any(thread.is_alive() for thread in threads) and len(times) < count:
            times += timed_posts(client, small, 1)
    for thread in threads:
        thread.join(180)
    return {"lognn_6x2": latency_summary(times), "background": finished}


def _during_finetune(client: httpx.Client, body: bytes, count: int, scenarios: list[dict]) -> tuple[list[float], dict]:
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
    times = timed_posts(client, body, count)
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

    store = servers.store_copy(args.model_store)
    scenarios = [request_body(dense_cell(90, 30, seed=99 + k), True) for k in range(40)]
    dense_body = request_bytes(dense_cell(90, 30), True)
    try:
        with (
            # Two GA solves at once for the isolation phase (the default allows one).
            servers.service(
                store,
                finetune_min_held_out="2",
                solver_concurrency='{"local-search": 2, "lognn-refine": 1, "ga": 2}',
            ) as ours_url,
            servers.floor() as base_url,
            httpx.Client(base_url=ours_url, timeout=120) as ours,
            httpx.Client(base_url=base_url, timeout=120) as base,
        ):
            rows = _payload_rows(ours, base, args)
            throughput = _throughput(ours_url, base_url, args)
            idle = latency_summary(timed_posts(ours, dense_body, args.finetune_requests))
            memory = _memory_mb(ours_url)
            isolation = _isolation(ours_url, 2000)
            print("  isolation done", flush=True)
            tuning_times, tuning = _during_finetune(ours, dense_body, args.finetune_requests, scenarios)
            idle_after = latency_summary(timed_posts(ours, dense_body, args.finetune_requests))
    finally:
        servers.remove_store(store)
    during_finetune = {**latency_summary(tuning_times), **tuning}
    results = {
        "payloads": rows,
        "throughput_90x30": throughput,
        "allocate_idle": idle,
        "memory_mb": memory,
        "isolation": isolation,
        "allocate_during_finetune": during_finetune,
        "allocate_idle_after_finetune": idle_after,
        "torch": torch.__version__,
        "cpus": os.cpu_count(),
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "load_average": " ".join(f"{value:.2f}" for value in os.getloadavg()),
    }
    results["ratio_p50_finetune_vs_idle"] = during_finetune["p50_ms"] / idle["p50_ms"]
    _print(results)
    write_results(args, results)
    return 0


def _print(results: dict) -> None:
    print(
        "\n| payload | links | bytes | floor p50 | /allocate p50 | /allocate p99 | solver p50 (inference_ms) "
        "| p50 / floor p50 | p99 / floor p50 |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for row in results["payloads"]:
        print(
            f"| {row['payload']} | {row['links']} | {row['bytes']} | {row['floor']['p50_ms']:.2f} ms | "
            f"{row['allocate']['p50_ms']:.2f} ms | {row['allocate']['p99_ms']:.2f} ms | "
            f"{row['inference_ms_p50']:.2f} ms | {row['ratio_p50']:.2f} | {row['ratio_p99_to_floor_p50']:.2f} |"
        )
    throughput = results["throughput_90x30"]
    print(
        f"\n90x30 at {throughput['clients']} concurrent clients: {throughput['allocate_per_s']:.0f} answers/s, "
        f"floor {throughput['floor_per_s']:.0f}/s, ratio {throughput['ratio']:.2f}"
    )
    isolation = results["isolation"]
    small = isolation["lognn_6x2"]
    print(
        f"\nlognn 6x2 while 2 ga + 1 local-search run: p50 {small['p50_ms']:.2f} ms, p99 {small['p99_ms']:.2f} ms, "
        f"n {small['n']}; background: {isolation['background']}"
    )
    print(f"memory after the payloads (MB): {results['memory_mb']}")
    tuning = results["allocate_during_finetune"]
    idle = results["allocate_idle"]
    print(
        f"dense 90x30 idle p50 {idle['p50_ms']:.2f} ms; during a fine-tune p50 {tuning['p50_ms']:.2f} ms, "
        f"p99 {tuning['p99_ms']:.2f} ms (ratio {results['ratio_p50_finetune_vs_idle']:.2f}); idle again p50 "
        f"{results['allocate_idle_after_finetune']['p50_ms']:.2f} ms"
    )
    print(
        f"the fine-tune ran {tuning['training_steps_during']} steps ({tuning['steps_per_s']:.2f}/s) during "
        f"that measurement, {tuning['steps_per_s_without_traffic']:.2f}/s without traffic"
    )
    print(
        f"{results['cpus']} CPUs, torch {results['torch']}, {results['date']}, load average {results['load_average']}"
    )
