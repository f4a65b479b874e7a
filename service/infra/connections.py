"""Connection deadlines for uvicorn: a client must send a request's headers within
``LOGNN_HEADER_TIMEOUT_S`` of connecting (or of its first byte on a kept-alive connection), or
its connection is closed; uvicorn's own ``timeout_keep_alive`` closes idle kept-alive
connections after ``LOGNN_KEEP_ALIVE_TIMEOUT_S``. Without the header deadline a client that
drips header bytes holds a socket and a file descriptor for as long as it likes
(docs/OPERATIONS.md, "Connections").
"""

from __future__ import annotations

import asyncio
import functools
from typing import Any

import h11
from uvicorn.protocols.http.h11_impl import H11Protocol

from service.infra.settings import Settings


class HeaderDeadlineProtocol(H11Protocol):
    """uvicorn's h11 protocol, with a deadline on each request's headers."""

    def __init__(self, *args: Any, header_timeout_s: float, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.header_timeout_s = header_timeout_s
        self._header_deadline: asyncio.TimerHandle | None = None

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._arm_header_deadline()

    def data_received(self, data: bytes) -> None:
        if self._header_deadline is None and self._awaiting_headers():
            self._arm_header_deadline()  # a new request begins on a kept-alive connection
        super().data_received(data)
        self._disarm_once_headers_arrived()

    def on_response_complete(self) -> None:
        super().on_response_complete()
        self._disarm_once_headers_arrived()  # a pipelined request may have been read just now

    def connection_lost(self, exc: Exception | None) -> None:
        self._disarm()
        super().connection_lost(exc)

    def _awaiting_headers(self) -> bool:
        # h11 leaves IDLE once a request's headers are complete.
        return self.conn.their_state is h11.IDLE

    def _arm_header_deadline(self) -> None:
        self._header_deadline = self.loop.call_later(self.header_timeout_s, self._header_deadline_passed)

    def _disarm_once_headers_arrived(self) -> None:
        if not self._awaiting_headers():
            self._disarm()

    def _disarm(self) -> None:
        if self._header_deadline is not None:
            self._header_deadline.cancel()
            self._header_deadline = None

    def _header_deadline_passed(self) -> None:
        self._header_deadline = None
        if self._awaiting_headers() and not self.transport.is_closing():
            self.transport.close()


def connection_options(settings: Settings) -> dict[str, Any]:
    """uvicorn.run's options for the connection deadlines of ``settings``. The protocol is a
    partial (uvicorn calls ``http`` with the protocol's arguments; any callable will do), which
    pickles for the worker processes of LOGNN_WORKERS > 1."""
    return {
        "http": functools.partial(HeaderDeadlineProtocol, header_timeout_s=settings.header_timeout_s),
        "timeout_keep_alive": settings.keep_alive_timeout_s,
    }
