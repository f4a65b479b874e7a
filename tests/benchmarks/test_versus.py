import argparse
from contextlib import ExitStack

import httpx
import pytest

from benchmarks import servers, versus
from benchmarks.cells import dense_cell, request_bytes
from service.cli import main


def test_a_baseline_that_is_not_a_source_tree_of_the_service_is_refused(tmp_path):
    with pytest.raises(SystemExit, match="not a source tree"):
        main(["bench", "versus", "--baseline", str(tmp_path), "--no-results"])


@pytest.mark.live  # three floor servers stand in for the floor, the baseline and this tree
def test_every_server_is_measured_and_the_ratios_are_to_the_floors_figures():
    args = argparse.Namespace(requests=8, rounds=2, clients=2, throughput_s=0.3)
    with ExitStack() as stack:
        urls = {name: stack.enter_context(servers.floor()) for name in versus.SERVERS}
        clients = {name: stack.enter_context(httpx.Client(base_url=url)) for name, url in urls.items()}
        figures = versus._measure(urls, clients, request_bytes(dense_cell(6, 2), True), args)
    rows = figures["servers"]
    assert list(rows) == list(versus.SERVERS)
    assert rows["floor"]["ratio_p50"] == rows["floor"]["throughput_ratio"] == 1.0
    for row in rows.values():
        assert row["n"] == 8
        assert row["answers_per_s"] > 0
        assert row["ratio_p50"] == pytest.approx(row["p50_ms"] / rows["floor"]["p50_ms"])
