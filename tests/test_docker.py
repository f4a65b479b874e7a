"""The Docker image's recipe: locked dependencies, an init process, a readiness health check,
a numeric non-root user, OCI labels and numba's kernel cache seed.

No Docker engine runs on the development machines, so these check the recipe itself.
"""

import re
import tomllib

from tests.conftest import REPO_ROOT

DOCKERFILE = (REPO_ROOT / "Dockerfile").read_text()


def normalised(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def locked() -> dict[str, str]:
    lines = (REPO_ROOT / "constraints.txt").read_text().splitlines()
    pins = [line.split("==") for line in lines if line and not line.startswith("#")]
    return {normalised(name): version for name, version in pins}


def test_every_runtime_dependency_is_pinned_exactly():
    project = tomllib.loads((REPO_ROOT / "pyproject.toml").read_text())["project"]
    names = [normalised(re.split(r"[<>=!~ \[;]", requirement)[0]) for requirement in project["dependencies"]]
    pins = locked()
    assert [name for name in names if name not in pins] == []
    assert pins["torch"] == "2.13.0"


def test_the_image_installs_the_locked_versions():
    assert "pip install -c constraints.txt ." in DOCKERFILE
    assert "COPY constraints.txt" in DOCKERFILE


def test_the_image_runs_under_an_init_and_checks_readiness():
    assert (
        'ENTRYPOINT ["/usr/bin/tini", "--"]' in DOCKERFILE and "install -y --no-install-recommends tini" in DOCKERFILE
    )
    healthcheck = DOCKERFILE[DOCKERFILE.index("HEALTHCHECK") :]
    assert "/readyz" in healthcheck.split("\n\n")[0] and "/healthz" not in healthcheck.split("\n\n")[0]


def test_the_image_runs_as_its_own_numeric_user():
    """Numeric, so that Kubernetes' runAsNonRoot can tell it is not root without a runAsUser."""
    uid = re.search(r"useradd\b.*--uid (\d+)", DOCKERFILE).group(1)
    gid = re.search(r"groupadd\b.*--gid (\d+)", DOCKERFILE).group(1)
    (user,) = re.findall(r"^USER (\S+)$", DOCKERFILE, re.M)
    assert user == f"{uid}:{gid}" and int(uid) != 0


def test_the_oci_labels_agree_with_the_package():
    project = tomllib.loads((REPO_ROOT / "pyproject.toml").read_text())["project"]
    labels = dict(re.findall(r"org\.opencontainers\.image\.([\w.]+)=\"([^\"]*)\"", DOCKERFILE))
    assert labels["version"] == project["version"]
    assert labels["licenses"] == project["license"]["text"]
    (base,) = re.findall(r"^FROM (\S+)$", DOCKERFILE, re.M)
    assert labels["base.name"].endswith(base.split("@")[0])


def test_the_image_seeds_numbas_cache_with_the_kernels_of_the_installed_package():
    """The seed is built where LOGNN_NUMBA_CACHE_SEED points, from the installed package's files
    (numba keys its cache by their paths; -P keeps /app's copy off the path)."""
    seed = re.search(r"LOGNN_NUMBA_CACHE_SEED=(\S+)", DOCKERFILE).group(1)
    build = re.search(r"^RUN NUMBA_CACHE_DIR=(\S+) python -P -m service\.serving\.kernel_cache ", DOCKERFILE, re.M)
    assert build is not None and build.group(1) == seed
    assert re.search(r"\bNUMBA_CACHE_DIR=/tmp/\S+$", DOCKERFILE, re.M)  # where a start copies it
