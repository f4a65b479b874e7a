"""A process that takes the writer lease of a store and holds it until killed (the lease tests).

Run: ``python -m tests.service.cluster.lease_child ROOT NAME``; it writes ``ROOT/held-NAME``
once the lease is its own.
"""

import sys
import threading
import time
from pathlib import Path

from service.cluster.lease import WriterLease

if __name__ == "__main__":
    root, name = Path(sys.argv[1]), sys.argv[2]
    lease = WriterLease(root)
    if lease.acquire(threading.Event()):
        (root / f"held-{name}").write_text(str(time.time()))
        while True:
            time.sleep(1)
