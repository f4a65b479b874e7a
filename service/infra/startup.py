"""The cyclic garbage collector paused while the server starts.

Importing torch, numba, fastapi and the service builds a few million objects, almost all of
them alive until the process ends, and the collector walks them again and again as they pile
up: about a sixth of the import time on the 2-core VM (docs/BENCHMARKS.md, "Start-up").
``lognn serve`` pauses it before it imports the app (:func:`pause`), and the app's lifespan
resumes it once the model is loaded and warmed up (:func:`resume`), after
:func:`gc.freeze` has moved everything alive then into the permanent generation: the collector
never walks the modules and the model again, which also shortens every later full collection
(a pause of the event loop). A cycle that became garbage during start-up is frozen too: a
one-off cost, bounded by what start-up itself allocates. A process that never paused (tests,
an app built by hand) is left as it is.
"""

from __future__ import annotations

import gc

_paused = False


def pause() -> None:
    """Stop automatic collections until :func:`resume` (if they are on)."""
    global _paused
    if gc.isenabled():
        gc.disable()
        _paused = True


def resume() -> None:
    """Freeze what start-up built and collect again, if :func:`pause` stopped the collector."""
    global _paused
    if _paused:
        _paused = False
        gc.freeze()
        gc.enable()
