"""The loopback balancer: connections go round-robin, a dead backend is skipped."""

import asyncio

import pytest

from service.commands.balancer import RoundRobin, backend_address


async def backend(name: bytes) -> tuple[asyncio.Server, int]:
    async def answer(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        request = await reader.readline()
        writer.write(name + b":" + request)
        await writer.drain()
        writer.close()

    server = await asyncio.start_server(answer, "127.0.0.1", 0)
    return server, server.sockets[0].getsockname()[1]


async def ask(port: int, line: bytes) -> bytes:
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    writer.write(line)
    await writer.drain()
    answer = await reader.read()
    writer.close()
    return answer


def test_connections_go_round_robin_and_skip_a_dead_backend():
    async def scenario() -> list[bytes]:
        (one, one_port), (two, two_port) = await backend(b"one"), await backend(b"two")
        dead = await asyncio.start_server(lambda r, w: None, "127.0.0.1", 0)
        dead_port = dead.sockets[0].getsockname()[1]
        dead.close()
        await dead.wait_closed()
        balancer = RoundRobin([("127.0.0.1", one_port), ("127.0.0.1", dead_port), ("127.0.0.1", two_port)])
        front = await asyncio.start_server(balancer.handle, "127.0.0.1", 0)
        port = front.sockets[0].getsockname()[1]
        answers = [await ask(port, f"hello {k}\n".encode()) for k in range(4)]
        for server in (front, one, two):
            server.close()
        return answers

    assert asyncio.run(scenario()) == [b"one:hello 0\n", b"two:hello 1\n", b"one:hello 2\n", b"two:hello 3\n"]


def test_a_backend_url_needs_a_host_and_port():
    assert backend_address("http://127.0.0.1:8001") == ("127.0.0.1", 8001)
    with pytest.raises(ValueError):
        backend_address("http://127.0.0.1")
