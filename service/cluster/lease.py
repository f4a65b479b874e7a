"""The writer lease: an exclusive ``flock`` on ``<store>/writer.lock`` plus a heartbeat file.

The lock is the lease: the kernel (or the NFS lock manager) releases it when its holder dies,
however it dies, so a standby writer blocked on it takes over without any timeout guessing.
The heartbeat (``writer.json``: pid, host, unix time) is for everyone else: a replica tells
"no writer" from "a busy writer" by its age, and ``lognn trainer --probe`` checks it for a
liveness probe. Heartbeat ages compare clocks of different hosts, so keep them in sync (NTP).
"""

from __future__ import annotations

import fcntl
import json
import logging
import os
import socket
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from model_store.files import atomic_write

from . import WRITER_HEARTBEAT, WRITER_LOCK

log = logging.getLogger(__name__)

HEARTBEAT_INTERVAL_S = 2.0
# A heartbeat older than this means no live writer (five missed beats).
HEARTBEAT_STALE_S = 10.0
# How often a standby tries the lock again, and how often it says that it still waits.
STANDBY_RETRY_S = 0.25
STANDBY_LOG_EVERY_S = 60.0


@dataclass(frozen=True)
class Heartbeat:
    pid: int
    host: str
    time: float

    def age_s(self) -> float:
        return time.time() - self.time


def read_heartbeat(root: Path) -> Heartbeat | None:
    """The writer's last heartbeat, or None when there is none or it is unreadable."""
    try:
        raw = json.loads((Path(root) / WRITER_HEARTBEAT).read_text())
        return Heartbeat(int(raw["pid"]), str(raw["host"]), float(raw["time"]))
    except (OSError, ValueError, KeyError, TypeError):
        return None


def writer_alive(root: Path, stale_after_s: float = HEARTBEAT_STALE_S) -> bool:
    """Whether a writer's heartbeat is younger than ``stale_after_s``."""
    beat = read_heartbeat(root)
    return beat is not None and beat.age_s() < stale_after_s


class WriterLease:
    """The exclusive lock on ``<root>/writer.lock``; held from :meth:`acquire` to :meth:`release`."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        self._fd: int | None = None
        self._beating = threading.Event()
        self._beat_thread: threading.Thread | None = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def try_acquire(self) -> bool:
        """Take the lock if it is free; never blocks."""
        self.root.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.root / WRITER_LOCK, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            return False
        self._fd = fd
        return True

    def acquire(self, stop: threading.Event) -> bool:
        """Wait as a standby until the lock is ours (True) or ``stop`` is set (False)."""
        last_note = 0.0
        while not stop.is_set():
            if self.try_acquire():
                log.info("took the writer lease on %s", self.root / WRITER_LOCK)
                return True
            if time.monotonic() - last_note >= STANDBY_LOG_EVERY_S:
                holder = read_heartbeat(self.root)
                who = f"pid {holder.pid} on {holder.host}" if holder else "another process"
                log.info("standby: the writer lease is held by %s; waiting to take over", who)
                last_note = time.monotonic()
            stop.wait(STANDBY_RETRY_S)
        return False

    def start_heartbeat(self, interval_s: float = HEARTBEAT_INTERVAL_S) -> None:
        """Write ``writer.json`` now and every ``interval_s`` on a daemon thread, while held."""
        self._beat()
        self._beating.clear()
        self._beat_thread = threading.Thread(target=self._beat_loop, args=(interval_s,), name="heartbeat", daemon=True)
        self._beat_thread.start()

    def _beat_loop(self, interval_s: float) -> None:
        while not self._beating.wait(interval_s):
            try:
                self._beat()
            except OSError as error:  # a full or flaky volume: keep the lease, say so
                log.error("could not write the writer heartbeat: %s", error)

    def _beat(self) -> None:
        beat = {"pid": os.getpid(), "host": socket.gethostname(), "time": time.time()}
        atomic_write(self.root / WRITER_HEARTBEAT, json.dumps(beat).encode())

    def release(self) -> None:
        """Stop the heartbeat, remove it (a clean exit says at once that no writer runs), unlock."""
        self._beating.set()
        if self._beat_thread is not None:
            self._beat_thread.join(5)
            self._beat_thread = None
        if self._fd is None:
            return
        (self.root / WRITER_HEARTBEAT).unlink(missing_ok=True)
        fcntl.flock(self._fd, fcntl.LOCK_UN)
        os.close(self._fd)
        self._fd = None
        log.info("gave the writer lease back")
