"""Large buffers go back to the operating system when they are freed.

glibc serves an allocation of at least its mmap threshold (128 KiB at first) with its own
mapping, which ``free`` unmaps. But the threshold is dynamic: each time such a block is freed,
it rises to that block's size (up to 32 MiB), so after the first refused 14 MB body the next
ones come from the heap and its per-thread arenas, which keep the pages. The server's RSS then
grew by 29-71 MB over ten refused bodies, depending on which solver threads read them
(tests/reliability/test_connections_and_limits.py). Setting the threshold fixes it, which
also turns the dynamic rule off. 1 MiB keeps the service's usual tensors (a 48k-link float64
column is 375 KiB) on the heap.
"""

from __future__ import annotations

import ctypes

# mallopt's parameter number for the mmap threshold (malloc.h), and the threshold set.
M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD_BYTES = 1 << 20


def map_large_buffers() -> bool:
    """Fix glibc's mmap threshold at :data:`MMAP_THRESHOLD_BYTES`; False where the C library
    is not glibc (nothing is changed there)."""
    try:
        # The process's own symbols, the C library's among them (no library search, no subprocess).
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    return bool(mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES))
