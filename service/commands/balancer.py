"""A small round-robin TCP load balancer on loopback, for ``lognn replicas`` and its benchmark.

Each client connection goes to the next backend in turn (a backend that refuses the
connection is skipped); bytes are then copied both ways until either side closes. It balances
connections, not requests: a keep-alive client stays on one replica, so load generators open
several connections. In production, use the orchestrator's load balancer (a Kubernetes
Service) instead. Run: ``python -m service.commands.balancer --port P URL [URL ...]``.
"""

from __future__ import annotations

import argparse
import asyncio
import itertools
import signal
import sys
from collections.abc import Sequence
from urllib.parse import urlsplit

CHUNK_BYTES = 1 << 16


async def _copy(source: asyncio.StreamReader, sink: asyncio.StreamWriter) -> None:
    try:
        while data := await source.read(CHUNK_BYTES):
            sink.write(data)
            await sink.drain()
    except (ConnectionError, asyncio.CancelledError):
        pass
    finally:
        sink.close()


class RoundRobin:
    """Hands each accepted connection to the next backend (host, port) that accepts it."""

    def __init__(self, backends: Sequence[tuple[str, int]]) -> None:
        self.backends = list(backends)
        self._turn = itertools.cycle(range(len(self.backends)))

    async def handle(self, client_reader: asyncio.StreamReader, client_writer: asyncio.StreamWriter) -> None:
        for _ in self.backends:
            host, port = self.backends[next(self._turn)]
            try:
                upstream_reader, upstream_writer = await asyncio.open_connection(host, port)
                break
            except OSError:
                continue
        else:
            client_writer.close()  # no backend answers: the client sees a closed connection
            return
        await asyncio.gather(_copy(client_reader, upstream_writer), _copy(upstream_reader, client_writer))


def backend_address(url: str) -> tuple[str, int]:
    parts = urlsplit(url)
    if parts.hostname is None or parts.port is None:
        raise ValueError(f"a backend URL needs a host and a port: {url!r}")
    return parts.hostname, parts.port


async def serve(host: str, port: int, backends: Sequence[tuple[str, int]]) -> None:
    balancer = RoundRobin(backends)
    server = await asyncio.start_server(balancer.handle, host, port, backlog=512)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for signum in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(signum, stop.set)
    print(f"balancing http://{host}:{port} over {len(backends)} backends", file=sys.stderr, flush=True)
    async with server:
        await stop.wait()


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="round-robin TCP load balancer (loopback)")
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, required=True)
    parser.add_argument("backends", nargs="+", help="backend URLs, e.g. http://127.0.0.1:8001")
    args = parser.parse_args(argv)
    asyncio.run(serve(args.host, args.port, [backend_address(url) for url in args.backends]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
