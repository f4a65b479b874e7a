"""Connections and large bodies (docs/RELIABILITY.md, "Nothing left behind"): a client that
drips its headers is cut off at the header deadline, an idle kept-alive one at the keep-alive
timeout, and refused 15 MB bodies leave the server's memory where it was."""

from __future__ import annotations

import contextlib
import http.client
import json
import socket
import time
from pathlib import Path

import pytest

from tests.conftest import fill_store

from .app import start_live
from .soundness import base_cell

pytestmark = pytest.mark.live  # a real server

HEADER_TIMEOUT_S = 1.0
KEEP_ALIVE_TIMEOUT_S = 1
DRIPPING_CLIENTS = 10


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("connections")
    fill_store(tmp / "model_store")
    env = {"LOGNN_HEADER_TIMEOUT_S": str(HEADER_TIMEOUT_S), "LOGNN_KEEP_ALIVE_TIMEOUT_S": str(KEEP_ALIVE_TIMEOUT_S)}
    service = start_live(tmp / "model_store", tmp / "server.log", env)
    yield service
    service.stop()


def connect(url: str) -> socket.socket:
    host, port = url.removeprefix("http://").split(":")
    connection = socket.create_connection((host, int(port)), timeout=5)
    connection.setblocking(False)
    return connection


def closed_by_server(connection: socket.socket) -> bool:
    try:
        return connection.recv(65536) == b""
    except BlockingIOError:
        return False  # open, nothing to read
    except OSError:
        return True  # reset


def test_connections_that_drip_their_headers_are_closed_at_the_deadline(live):
    clients = [connect(live.url) for _ in range(DRIPPING_CLIENTS)]
    for connection in clients:
        connection.send(b"GET /healthz HTTP/1.1\r\nHost: x\r\n")
    started = time.monotonic()
    # Drip one header line each 0.2 s for three deadlines: an open connection stays open.
    while time.monotonic() - started < 3 * HEADER_TIMEOUT_S:
        for number, connection in enumerate(clients):
            with contextlib.suppress(OSError):  # closed by the server
                connection.send(f"X-Drip-{number}: {time.monotonic()}\r\n".encode())
        time.sleep(0.2)
    still_open = [connection for connection in clients if not closed_by_server(connection)]
    print(f"{len(still_open)} of {DRIPPING_CLIENTS} dripping connections open after {3 * HEADER_TIMEOUT_S:g} s")
    assert not still_open
    silent = connect(live.url)  # connects and sends nothing at all
    time.sleep(2 * HEADER_TIMEOUT_S)
    assert closed_by_server(silent)
    for connection in [*clients, silent]:
        connection.close()


def test_a_prompt_request_on_a_kept_alive_connection_is_served_then_closed_when_idle(live):
    host, port = live.url.removeprefix("http://").split(":")
    connection = http.client.HTTPConnection(host, int(port), timeout=5)
    for _ in range(3):  # the last request comes more than one header deadline after connecting
        connection.request("GET", "/healthz")
        response = connection.getresponse()
        assert response.status == 200 and response.read() == b'{"status":"ok"}'
        time.sleep(0.6 * KEEP_ALIVE_TIMEOUT_S)
    assert connection.sock is not None  # one connection served all three
    connection.sock.settimeout(5 * KEEP_ALIVE_TIMEOUT_S)
    assert connection.sock.recv(65536) == b""  # then closed, idle, by the keep-alive timeout
    connection.close()


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise AssertionError("no VmRSS")


@pytest.mark.slow
def test_ten_refused_15_mb_bodies_leave_the_server_no_larger(live):
    users = [{"id": f"u{i}", "task_size": 0.5} for i in range(405_000)]
    body = json.dumps({**base_cell(), "users": users}).encode()
    assert 12 * 2**20 < len(body) < 16 * 2**20
    with live.client() as client:
        assert client.post("/allocate", json=base_cell()).status_code == 200
        before = rss_mb(live.process.pid)
        timings = []
        for _ in range(10):
            started = time.monotonic()
            response = client.post("/allocate", content=body, headers={"Content-Type": "application/json"})
            timings.append(time.monotonic() - started)
            assert response.status_code == 413, response.text[:300]
            assert response.json()["error"]["details"][0]["field"] == "users"
        after = rss_mb(live.process.pid)
    print(
        f"RSS {before:.0f} MB before, {after:.0f} MB after ten refused {len(body) / 2**20:.1f} MB bodies "
        f"({after - before:+.0f} MB); each refused in {min(timings):.2f}-{max(timings):.2f} s"
    )
    assert after - before <= 50
