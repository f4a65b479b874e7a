"""The serving pod's filesystem, reproduced on this machine: a read-only root with only /tmp
(the emptyDir) and the store claim writable.

The process runs in a private mount namespace (``unshare -m``) in which the directories that
hold the code, the interpreter, its packages and HOME are bind-mounted read-only and /tmp is
a fresh tmpfs. It gets the serving container's environment from the manifests, seeds an empty
store as the init container does, and must then become ready and answer with the model and
with an iterative solver (whose processes are spawned). This catches a write outside /tmp and
the store that only a read-only root reveals, as numba's on-disk cache did. Needs root (for
the mount namespace); elsewhere it is skipped.
"""

from __future__ import annotations

import os
import shlex
import subprocess
import sys

import httpx
import pytest

from tests.conftest import REPO_ROOT, LiveService, free_port
from tests.deploy.test_manifests import effective_env, main_container, workload
from tests.service.api.payloads import dense_body

# Everything this machine's interpreter, packages, code and HOME live under; the pod's image
# has its own layout, but the same rule: nothing outside /tmp and the store is writable.
READ_ONLY = ["/work", "/root", "/home", "/usr", "/etc", "/var", "/opt", "/srv"]
SHIPPED_STORE = REPO_ROOT / "model_store"  # stands for the image's /app/model_store


def namespaces_available() -> bool:
    if os.geteuid() != 0:
        return False
    probe = subprocess.run(["unshare", "-m", "true"], capture_output=True)
    return probe.returncode == 0


def pod_script(store: str) -> str:
    """Mount the pod's layout, check it is read-only, seed the store, then exec the server."""
    binds = " ".join(shlex.quote(path) for path in READ_ONLY if os.path.isdir(path) and not os.path.islink(path))
    python = shlex.quote(sys.executable)
    return f"""
set -e
for dir in {binds}; do mount --bind "$dir" "$dir"; mount -o remount,bind,ro "$dir"; done
mount -t tmpfs -o size=256m,mode=1777 tmpfs /tmp
if touch {shlex.quote(str(REPO_ROOT))}/.read-only-probe 2>/dev/null; then echo "root is writable"; exit 3; fi
mkdir {store}
{python} -m model_store.seed {shlex.quote(str(SHIPPED_STORE))} {store}
exec {python} -m service.cli serve
"""


@pytest.mark.slow
@pytest.mark.skipif(not namespaces_available(), reason="needs root and mount namespaces")
def test_the_serving_pod_runs_on_a_read_only_root(tmp_path):
    container = main_container(workload("serve"), "serve")
    pod_env = effective_env(container)
    port = free_port()
    store = "/tmp/store"  # inside the namespace's tmpfs, as the claim is a volume of its own
    environment = {
        **{name: value for name, value in os.environ.items() if not name.startswith(("LOGNN_", "NUMBA_"))},
        **pod_env,
        # loopback only on this machine, and a free port; the rest is the pod's
        "LOGNN_HOST": "127.0.0.1",
        "LOGNN_PORT": str(port),
        "LOGNN_MODEL_STORE": store,
        "LOGNN_WARMUP_SIZES": "[[6, 2]]",
        "PYTHONPATH": str(REPO_ROOT),
        "PYTHONDONTWRITEBYTECODE": "1",  # as the image sets it
    }
    log_path = tmp_path / "pod.log"
    with log_path.open("wb") as log_file:
        process = subprocess.Popen(
            ["unshare", "-m", "sh", "-c", pod_script(store)],
            cwd=REPO_ROOT,
            env=environment,
            stdout=log_file,
            stderr=subprocess.STDOUT,
        )
    pod = LiveService(f"http://127.0.0.1:{port}", process, log_path)
    try:
        pod.wait_ready(timeout=180)
        headers = {"Authorization": f"Bearer {pod_env['LOGNN_API_TOKEN']}"}
        with httpx.Client(base_url=pod.url, timeout=60, headers=headers) as client:
            model = client.post("/allocate", json=dense_body())
            searched = client.post("/allocate", json=dense_body(solver="local-search"))
        assert model.status_code == 200, model.text
        assert model.json()["model_version"] is not None  # the seeded store's version serves
        assert searched.status_code == 200, searched.text
        assert "seeded" in pod.log()
    finally:
        pod.stop()
    assert "Read-only file system" not in pod.log()
