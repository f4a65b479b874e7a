"""A child process's lifeline: it exits within about a second of its parent's death, however
the parent died (``kill -9`` included), so a crashed server leaves no solver, job or helper
process behind (docs/RELIABILITY.md, "Nothing left behind").

Every child the service starts calls :func:`install` first with the pid of the process that
started it. Two mechanisms, since neither is enough alone:

- on Linux, ``PR_SET_PDEATHSIG`` has the kernel signal the child at once. The kernel sends it
  when the *thread* that started the child exits, not only the process, so the handler exits
  only when the parent really is gone (``os.getppid()`` is no longer the parent's pid);
- a daemon thread polls ``os.getppid()`` every :data:`POLL_S` seconds: on other systems, for
  a parent that died before the signal was set up, and while the main thread is busy in C
  code (Python runs signal handlers between bytecodes of the main thread only).

The multiprocessing resource tracker needs none: it exits when the last process holding its
pipe (the server and these children) is gone.

Work that must not be cut in half, a publish the parent already agreed to, runs inside
:func:`finishing`: an orphan finishes it, then exits.
"""

from __future__ import annotations

import ctypes
import logging
import os
import signal
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager

log = logging.getLogger(__name__)

POLL_S = 0.5
# The exit status of a process that outlived its parent (EX_SOFTWARE would mislead; 75 is
# EX_TEMPFAIL: the work was abandoned, not failed).
ORPHAN_EXIT_CODE = 75
_PR_SET_PDEATHSIG = 1
# A signal nothing else in the service uses, so its handler can tell the parent's death apart.
LIFELINE_SIGNAL = signal.SIGUSR2

# Held while a process finishes work it must not abandon (see finishing()).
_finishing = threading.Lock()
_parent_pid: int | None = None


def install(parent_pid: int) -> None:
    """Tie this process's life to ``parent_pid``; exits at once if that parent is already gone."""
    global _parent_pid
    if _parent_pid is not None:
        return
    _parent_pid = parent_pid
    if threading.current_thread() is threading.main_thread():
        signal.signal(LIFELINE_SIGNAL, _on_signal)
        _ask_kernel_to_signal()
    threading.Thread(target=_watch, name="lifeline", daemon=True).start()
    if orphaned():
        _exit()


def orphaned() -> bool:
    """The parent this process was tied to has died (this process was re-parented)."""
    return _parent_pid is not None and os.getppid() != _parent_pid


@contextmanager
def finishing() -> Iterator[None]:
    """Work an orphan completes before it exits (the lifeline waits for it)."""
    with _finishing:
        yield


def _ask_kernel_to_signal() -> None:
    if not sys.platform.startswith("linux"):
        return
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(_PR_SET_PDEATHSIG, int(LIFELINE_SIGNAL), 0, 0, 0) != 0:
            log.warning("prctl(PR_SET_PDEATHSIG) failed (errno %d); the parent watch alone applies", ctypes.get_errno())
    except (OSError, AttributeError) as error:  # no libc with prctl: the watch thread alone
        log.warning("prctl is not available (%s); the parent watch alone applies", error)


def _on_signal(signum: int, frame: object) -> None:
    # Sent as well when the parent's starting thread exits: only a real orphan leaves, and one
    # inside finishing() is left to the watch thread, which waits for it.
    if orphaned() and _finishing.acquire(blocking=False):
        _exit()


def _watch() -> None:
    while not orphaned():
        time.sleep(POLL_S)
    with _finishing:
        _exit()


def _exit() -> None:
    # os._exit: no atexit handlers or finalizers of a process whose parent, which owned the
    # shared files, pipes and semaphores, is gone.
    os._exit(ORPHAN_EXIT_CODE)
