"""Admission control: a bounded number of requests at work, a short FIFO queue behind them.

A request over the limit waits in the queue (first come, first served) for up to the queue's
wait; a request that finds the queue full, or waits out that time, is refused with an
honest ``Retry-After``: the time the work ahead of it should take to drain, from the recent
service times (never below 1 s, the header's resolution). A refusal is also a promise: room
in the queue is kept for it until its ``Retry-After`` plus a grace, so a client that backs off
for that long finds room even while others send without pause. Without it, a polite client
could be refused at every try by clients whose next request arrives the moment a slot frees.
The promised room is bounded by the queue's own length, so the queue at most doubles.

Every method runs on the event loop (no locks needed). Overload is shed here, by refusals, and
never by /readyz: a replica that left its Service under load would push its share onto the others.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections import deque
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager, suppress

# Weight of the newest service time in the moving average that sizes Retry-After.
_SMOOTHING = 0.1
# Seconds beyond its Retry-After that room stays promised to a refused request.
PROMISE_GRACE_S = 1.0


def _now() -> float:
    return time.monotonic()


class Overloaded(Exception):
    """The request was not admitted; ``retry_after_s`` is the honest wait before retrying."""

    def __init__(self, message: str, retry_after_s: int) -> None:
        super().__init__(message)
        self.retry_after_s = retry_after_s


class Admission:
    """At most ``limit`` requests at work, at most ``queue_length`` more waiting up to ``wait_s``."""

    def __init__(self, name: str, limit: int, queue_length: int, wait_s: float) -> None:
        self.name = name
        self.limit = limit
        self.queue_length = queue_length
        self.wait_s = wait_s
        self.in_flight = 0
        self._waiting: deque[asyncio.Future[None]] = deque()
        self._mean_service_s = 0.01
        self._promises: list[float] = []  # monotonic expiry of each room promised to a refusal

    @property
    def waiting(self) -> int:
        return len(self._waiting)

    def retry_after_s(self) -> int:
        """Seconds for the work at hand and in the queue to drain at the recent pace (>= 1)."""
        ahead = self.in_flight + self.waiting + 1
        return max(1, math.ceil(ahead * self._mean_service_s / self.limit))

    @asynccontextmanager
    async def slot(self) -> AsyncIterator[None]:
        """Hold one slot for the body of the ``async with``; raises :class:`Overloaded`."""
        await self._acquire()
        started = time.perf_counter()
        try:
            yield
        finally:
            elapsed = time.perf_counter() - started
            self._mean_service_s += _SMOOTHING * (elapsed - self._mean_service_s)
            self._release()

    async def _acquire(self) -> None:
        if self.in_flight < self.limit and not self._waiting:
            self.in_flight += 1
            return
        if self.waiting >= self._room():
            raise self._refusal(f"{self.in_flight} {self.name} requests are at work and {self.waiting} are queued")
        if self.waiting >= self.queue_length:
            self._promises.remove(min(self._promises))  # this arrival takes the oldest promised room
        turn: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        self._waiting.append(turn)
        try:
            # The slot is handed over (in_flight counted) by _release when the turn comes.
            await asyncio.wait_for(asyncio.shield(turn), self.wait_s)
        except TimeoutError:
            if turn.done() and not turn.cancelled():
                return  # the slot arrived just as the wait ran out: keep it
            self._forget(turn)
            raise self._refusal(
                f"waited {self.wait_s:g} s in the {self.name} queue behind {self.in_flight} requests at work"
            ) from None
        except asyncio.CancelledError:
            if turn.done() and not turn.cancelled():
                self._release()  # the client left after its turn came: pass the slot on
            else:
                self._forget(turn)
            raise

    def _forget(self, turn: asyncio.Future[None]) -> None:
        turn.cancel()
        with suppress(ValueError):
            self._waiting.remove(turn)

    def _release(self) -> None:
        while self._waiting:
            turn = self._waiting.popleft()
            if not turn.done():
                turn.set_result(None)  # in_flight stays: the slot passes to the next in line
                return
        self.in_flight -= 1

    def _room(self) -> int:
        """The queue's length now: its own plus the rooms still promised to refused requests."""
        now = _now()
        self._promises = [expiry for expiry in self._promises if expiry > now]
        return self.queue_length + len(self._promises)

    def _refusal(self, reason: str) -> Overloaded:
        retry = self.retry_after_s()
        if len(self._promises) < self.queue_length:
            self._promises.append(_now() + retry + PROMISE_GRACE_S)
        return Overloaded(f"{reason} (limit {self.limit}, queue {self.queue_length}); retry after {retry} s", retry)
