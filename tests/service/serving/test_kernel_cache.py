"""numba's kernel cache seeded from a copy: the copied kernels load without compiling."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from model_store import SHIPPED_ROOT
from service.serving.kernel_cache import seed_numba_cache
from tests.conftest import REPO_ROOT, fill_store

KERNEL_MODULE = """
import numba

@numba.njit(cache=True)
def doubled(x):
    return 2.0 * x
"""

CALL_AND_COUNT = (
    "import json, tiny_kernel; tiny_kernel.doubled(1.5); stats = tiny_kernel.doubled.stats; "
    "print(json.dumps({'hits': sum(stats.cache_hits.values()), 'misses': sum(stats.cache_misses.values())}))"
)

# The server's warm-up on the shipped store's active version, with the default warm-up sizes.
WARM_UP = f"""
from pathlib import Path
from service.infra.metrics import Metrics
from service.infra.settings import Settings
from service.infra.storage import open_store
from service.serving.models import ModelHolder
holder = ModelHolder(Settings(), open_store(Path({str(SHIPPED_ROOT)!r})), Metrics())
holder.load_and_warm_up(lambda version: None, "local-search")
holder.shutdown()
assert holder.ready
"""

# Every kernel of the service's modules that ran in this process, by whether it was compiled.
COUNT_SERVICE_KERNELS = """
import json, sys
from numba.core.registry import CPUDispatcher
kernels = {id(value): value for name, module in list(sys.modules.items()) if name.startswith("service.")
           for value in vars(module).values() if isinstance(value, CPUDispatcher)}.values()
print(json.dumps({"hits": sum(sum(k.stats.cache_hits.values()) for k in kernels),
                  "misses": sum(sum(k.stats.cache_misses.values()) for k in kernels)}))
"""


def run_python(code: str, cache_dir: Path, cwd: Path) -> dict:
    """``code`` in a fresh interpreter with NUMBA_CACHE_DIR=``cache_dir``; its last line as JSON."""
    env = {**os.environ, "NUMBA_CACHE_DIR": str(cache_dir), "PYTHONPATH": f"{cwd}{os.pathsep}{REPO_ROOT}"}
    result = subprocess.run([sys.executable, "-c", code], cwd=cwd, env=env, capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    return json.loads(result.stdout.strip().splitlines()[-1])


@pytest.mark.live  # fresh interpreters: a kernel loaded here stays loaded
def test_a_copied_cache_loads_without_compiling(tmp_path):
    (tmp_path / "tiny_kernel.py").write_text(KERNEL_MODULE)
    seed, cache = tmp_path / "seed", tmp_path / "cache"
    assert run_python(CALL_AND_COUNT, seed, tmp_path) == {"hits": 0, "misses": 1}
    assert seed_numba_cache(seed, str(cache))
    assert run_python(CALL_AND_COUNT, cache, tmp_path) == {"hits": 1, "misses": 0}


def test_a_cache_already_there_is_kept(tmp_path):
    seed, cache = tmp_path / "seed", tmp_path / "cache"
    seed.mkdir()
    (seed / "from-the-seed").write_text("seed")
    cache.mkdir()
    (cache / "own").write_text("own")
    assert not seed_numba_cache(seed, str(cache))
    assert sorted(path.name for path in cache.iterdir()) == ["own"]


def test_an_empty_cache_directory_is_seeded(tmp_path):
    seed, cache = tmp_path / "seed", tmp_path / "cache"
    (seed / "module_dir").mkdir(parents=True)
    (seed / "module_dir" / "kernel.nbi").write_bytes(b"index")
    cache.mkdir()  # an emptyDir mount point
    assert seed_numba_cache(seed, str(cache))
    assert (cache / "module_dir" / "kernel.nbi").read_bytes() == b"index"


@pytest.mark.parametrize("with_seed", [False, True])
def test_nothing_is_copied_without_a_seed_or_a_cache_directory(tmp_path, with_seed):
    seed = tmp_path / "seed"
    if with_seed:
        seed.mkdir()
        assert not seed_numba_cache(seed, None)
    else:
        assert not seed_numba_cache(None, str(tmp_path / "cache"))
        assert not seed_numba_cache(seed, str(tmp_path / "cache"))  # named but absent
    assert not (tmp_path / "cache").exists()


@pytest.mark.live
@pytest.mark.slow  # compiles every kernel once (a minute or two on the 2-core VM)
def test_lognn_serve_seeds_an_empty_cache_with_the_images_kernels(tmp_path, start_service):
    """What the Dockerfile builds, copied by ``lognn serve`` into an empty NUMBA_CACHE_DIR: the
    server's whole warm-up then loads every kernel it calls and compiles none."""
    seed, cache = tmp_path / "seed", tmp_path / "cache"
    build = [sys.executable, "-m", "service.serving.kernel_cache", str(SHIPPED_ROOT)]
    subprocess.run(build, cwd=REPO_ROOT, env={**os.environ, "NUMBA_CACHE_DIR": str(seed)}, check=True)
    server = start_service(
        fill_store(tmp_path / "store").root, LOGNN_NUMBA_CACHE_SEED=str(seed), NUMBA_CACHE_DIR=str(cache)
    )
    assert "seeded numba's cache" in server.log()
    counts = run_python(WARM_UP + COUNT_SERVICE_KERNELS, cache, REPO_ROOT)
    assert counts["misses"] == 0 and counts["hits"] > 0, counts


def test_the_copy_leaves_no_partial_file(tmp_path):
    seed, cache = tmp_path / "seed", tmp_path / "cache"
    (seed / "module_dir").mkdir(parents=True)
    for name in ("kernel.nbi", "kernel-1.nbc"):
        (seed / "module_dir" / name).write_bytes(name.encode())
    assert seed_numba_cache(seed, str(cache))
    assert sorted(path.name for path in (cache / "module_dir").iterdir()) == ["kernel-1.nbc", "kernel.nbi"]
