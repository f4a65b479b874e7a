"""End to end over loopback: ``lognn simulate`` and the README example against a live uvicorn server."""

from __future__ import annotations

import asyncio
import csv
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from clients import AsyncLognnClient
from clients.mec_cell import uniform_scenario
from tests.conftest import fill_store

pytestmark = pytest.mark.live  # a real server and CLI runs against it

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.slow  # a live end-to-end run of 12-33 s: make test-all and CI run it
# The simulation runs on a server of its own, the integration example on the module's
# (live_service), at the default publish gate.


def test_simulate_runs_slots_and_one_finetune_against_a_live_server(start_service, tmp_path):
    # Its own server, whose gate judges on one held-out cell: the loop is under test here, and a
    # 4-slot run holds out too few cells for the default gate (which would refuse the job at once).
    service = start_service(fill_store(tmp_path / "model_store").root, LOGNN_FINETUNE_MIN_HELD_OUT="1")
    live_server = service.url
    with service.client() as http:
        serving = http.get("/readyz").json()["model_version"]
    command = [
        sys.executable,
        "-m",
        "service.cli",
        "simulate",
        "--url",
        live_server,
        "--steps",
        "4",
        "--users",
        "9",
        "--servers",
        "3",
        "--seed",
        "1",
        "--compare-every",
        "2",
        "--finetune-every",
        "2",
        "--max-finetunes",
        "1",
        "--finetune-steps",
        "3",
        "--min-finetune-cells",
        "2",
        "--final-wait",
        "90",
        "--out",
        str(tmp_path),
    ]
    finished = subprocess.run(
        command, capture_output=True, text=True, timeout=150, cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)}
    )
    assert finished.returncode == 0, finished.stdout + finished.stderr
    rows = list(csv.DictReader((tmp_path / "simulation.csv").open()))
    assert [int(row["slot"]) for row in rows] == [0, 1, 2, 3]
    assert all(float(row["delay_mean"]) > 0 and float(row["inference_ms"]) > 0 for row in rows)
    assert rows[0]["gap"] != "nan" and rows[1]["gap"] == "nan"  # compared on slots 0 and 2 only
    # By default the controller waits for the job it started, so it ends on the same slot.
    assert re.search(r"finetune \S+ started \(schedule, 3 cells\); finetune \S+ (succeeded|rejected)", rows[2]["event"])
    # Slot 2 is compared and has a previous association: lognn-refine is timed cold and warm.
    assert float(rows[2]["refine_cold_ms"]) > 0 and float(rows[2]["refine_warm_ms"]) > 0
    assert float(rows[2]["refine_warm_delay"]) <= float(rows[2]["refine_cold_delay"]) * (1 + 1e-9)
    assert all(int(row["local_cpus"]) >= 0 and int(row["unserved"]) >= 0 for row in rows)
    summary = json.loads(finished.stdout.split("# summary ", 1)[1].splitlines()[0])
    assert summary["slots"] == 4 and re.fullmatch(r"\S+:(succeeded|rejected)", summary["finetunes"][0])
    assert f"# mean gap of model version {serving}:" in finished.stdout and summary["warm_start"]["slots"] == 1
    assert (tmp_path / "simulation.png").read_bytes()[:4] == b"\x89PNG"
    # The server's whole output so far, a fine-tune job included, is one JSON object per line.
    lines = service.log().splitlines()
    assert lines and all(isinstance(json.loads(line), dict) for line in lines)


@pytest.mark.slow  # a live end-to-end run of 12-33 s: make test-all and CI run it
def test_the_integration_example_and_the_async_client_work(live_service):
    live_server = live_service.url
    text = (ROOT / "docs" / "INTEGRATION.md").read_text()
    example = re.search(r"```python\n(.*?)```", text, re.S).group(1)
    finished = subprocess.run(
        [sys.executable, "-c", example],
        capture_output=True,
        text=True,
        timeout=150,
        cwd=ROOT,
        env={**os.environ, "LOGNN_URL": live_server, "PYTHONPATH": str(ROOT)},
    )
    assert finished.returncode == 0, finished.stdout + finished.stderr
    lines = finished.stdout.splitlines()
    assert sum(line.startswith("slot ") for line in lines) == 5
    assert re.match(r"(succeeded|rejected) held-out delay:", lines[-2]), finished.stdout
    assert re.match(r"publish gate: (accepted|rejected) - \S", lines[-1]), finished.stdout

    async def talk():
        async with AsyncLognnClient(base_url=live_server) as client:
            answer = await client.allocate(uniform_scenario(5, 2, seed=9))
            return answer, await client.models(), await client.ready()

    answer, listing, ready = asyncio.run(talk())
    assert ready.ok and answer.model_version == listing.serving and len(answer.users) == 5
