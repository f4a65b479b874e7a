"""numba's on-disk kernel cache, seeded from a copy built with the image.

Each ``cache=True`` kernel compiles at its first call (about 30 s for all of them on the 2-core
VM) and is then loaded from ``NUMBA_CACHE_DIR``. A pod's cache directory is an emptyDir, so a
fresh pod would compile them all before it is ready. The image therefore compiles every kernel
once at build time (``python -m service.serving.kernel_cache STORE``, with ``NUMBA_CACHE_DIR``
naming the seed directory), and ``lognn serve`` copies that seed into an empty
``NUMBA_CACHE_DIR`` (``LOGNN_NUMBA_CACHE_SEED``, :func:`seed_numba_cache`) before it imports
numba. numba keeps a cached kernel while its source file's modification time and size are the
ones recorded and the CPU model and features are the build host's; otherwise it compiles, as
without a seed. This module imports neither torch nor numba until it compiles.
"""

from __future__ import annotations

import argparse
import logging
import os
import shutil
import time
from pathlib import Path

log = logging.getLogger(__name__)


def seed_numba_cache(seed: Path | None, cache_dir: str | None) -> bool:
    """Copy the kernel cache ``seed`` into ``cache_dir`` (``NUMBA_CACHE_DIR``) when that is
    absent or empty, and say whether it did. A cache already there (a restarted container's)
    is kept; a copy that fails leaves numba to compile what it misses."""
    if seed is None or not cache_dir:
        return False
    target = Path(cache_dir)
    if target.is_dir() and any(target.iterdir()):
        return False
    if not seed.is_dir():
        log.warning("the numba cache seed %s is not a directory; the kernels compile at their first use", seed)
        return False
    started = time.perf_counter()
    try:
        shutil.copytree(seed, target, copy_function=_copy_whole, dirs_exist_ok=True)
    except OSError as error:
        log.warning("could not copy the numba cache seed %s to %s (%s); the kernels compile", seed, target, error)
        return False
    log.info("seeded numba's cache %s from %s in %.2f s", target, seed, time.perf_counter() - started)
    return True


def _copy_whole(source: str, destination: str) -> None:
    """Copy one file so that it appears whole: a server that starts beside this one with the
    same cache directory sees each index either complete or absent (then it compiles), never
    cut short (which numba's loader would raise on)."""
    partial = f"{destination}.{os.getpid()}.partial"
    shutil.copy2(source, partial)
    os.replace(partial, destination)


def compile_every_kernel(store_root: Path) -> None:
    """Compile (or load) every kernel a server or a solver process calls, into
    ``NUMBA_CACHE_DIR``: the server's warm-up on the store's active version, then each
    solver once on a small cell, as a solver process's warm-up runs it."""
    from model_store import StoreError
    from service.infra.metrics import Metrics
    from service.infra.settings import Settings
    from service.infra.storage import open_store
    from service.serving.isolation import solve_request, warm_up_request
    from service.serving.models import ModelHolder
    from service.solvers import SOLVERS

    settings = Settings(model_store=store_root)
    store = open_store(store_root)
    holder = ModelHolder(settings, store, Metrics())
    holder.load_and_warm_up(lambda version: None, "local-search")
    holder.shutdown()
    if holder.serving is None:
        raise StoreError(f"no usable model version under {store_root}: {holder.not_ready_reason}")
    for solver in SOLVERS:
        solve_request(warm_up_request(solver, None), holder.serving.model)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m service.serving.kernel_cache",
        description="compile every numba kernel into NUMBA_CACHE_DIR (the image's cache seed)",
    )
    parser.add_argument("store", type=Path, help="a model store with a loadable version")
    args = parser.parse_args(argv)
    if not os.environ.get("NUMBA_CACHE_DIR"):
        parser.error("set NUMBA_CACHE_DIR to the directory that receives the kernels")
    compile_every_kernel(args.store)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
