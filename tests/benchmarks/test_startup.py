import json
import subprocess
import sys
import time

import pytest

from benchmarks.startup import Process, Start, descendants, memory_kb, ratio_figures, role_of, table
from service.cli import main


@pytest.mark.live  # a child and a grandchild
def test_descendants_reach_grandchildren_and_memory_reads_proc():
    script = "import subprocess, sys, time; subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(30)']); time.sleep(30)"
    parent = subprocess.Popen([sys.executable, "-c", script])
    try:
        deadline = 50
        while len(descendants(parent.pid)) < 1 and deadline:
            subprocess.run(["sleep", "0.1"])
            deadline -= 1
        (grandchild,) = descendants(parent.pid)
        assert memory_kb(grandchild, "/status", "VmRSS:") > 1000  # a Python interpreter: megabytes
        assert memory_kb(grandchild, "/smaps_rollup", "Pss:") > 0
    finally:
        parent.kill()
        parent.wait()
    assert memory_kb(parent.pid, "/status", "VmRSS:") == 0  # gone: 0, not an error


def test_the_table_has_a_row_per_server_and_the_ratios_are_the_services_medians_over_the_floors():
    floor = [
        Start("floor", 1.0, 1.0, [Process("server", 40, 60)]),
        Start("floor", 2.0, 2.0, [Process("server", 44, 60)]),
    ]
    service = [
        Start("lognn serve", 2.0, 5.0, [Process("server", 300, 380), Process("spawned process", 100, 330)]),
        Start("lognn serve", 3.0, 7.0, [Process("server", 280, 380)]),
    ]
    rendered = table([floor[0], service[0], floor[1], service[1]]).splitlines()
    assert rendered[3] == "| 1 | lognn serve | 2.00 | 5.00 | server 300, spawned process 100 | 400 |"
    assert rendered[4].startswith("| 2 | floor | 2.00 |")
    assert len(rendered) == 6
    assert ratio_figures([*floor, *service]) == pytest.approx(
        {"healthz_s": 2.5 / 1.5, "readyz_s": 6.0 / 1.5, "total_pss_mb": 340 / 42}
    )


@pytest.mark.live  # a child process
def test_a_spawned_process_is_named_by_its_role():
    import multiprocessing

    context = multiprocessing.get_context("spawn")
    child = context.Process(target=time.sleep, args=(30,))
    child.start()
    try:
        assert role_of(child.pid) == "spawned process"
    finally:
        child.kill()
        child.join()
    assert role_of(child.pid) == "gone"


@pytest.mark.live  # real servers
def test_a_round_times_the_floor_and_a_real_server(monkeypatch, capsys, tmp_path):
    monkeypatch.setenv("LOGNN_WARMUP_SIZES", "[[6, 2]]")  # a short warm-up keeps this run short
    assert main(["bench", "startup", "--runs", "1", "--results", str(tmp_path / "startup.json")]) == 0
    rows = [line.strip("|").split("|") for line in capsys.readouterr().out.splitlines()[2:4]]
    assert [row[1].strip() for row in rows] == ["floor", "lognn serve"]
    for row in rows:
        assert 0 < float(row[2]) <= float(row[3]) < 120
    recorded = json.loads((tmp_path / "startup.json").read_text())["figures"]
    floor, service = recorded["starts"]
    assert [process["role"] for process in service["processes"]] == ["server"]  # no solver process at start
    assert service["total_pss_mb"] > 100 > floor["total_pss_mb"] > 10  # torch alone takes more; the floor has none
    assert recorded["ratios"]["readyz_s"] == pytest.approx(service["readyz_s"] / floor["readyz_s"])
