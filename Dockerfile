# The LOGNN allocation service on CPU torch, serving the model store baked into the image.
#   docker build -t lognn .
#   docker run -p 8000:8000 -e LOGNN_API_TOKEN=... -e LOGNN_ADMIN_TOKEN=... lognn
# Set both tokens: the image listens on every interface (docs/OPERATIONS.md, "Docker").
#
# The base is named by tag, not yet pinned by digest: the digest could not be looked up where
# this file was last edited (no registry access), and an invented one would fail the build.
# To pin it, and again to take the base's security fixes:
#   docker buildx imagetools inspect python:3.11-slim --format '{{json .Manifest.Digest}}'
# then write FROM python:3.11-slim@sha256:<that digest> (and the same in base.digest below).
FROM python:3.11-slim

# OCI annotations; version follows pyproject.toml (tests/test_docker.py checks it).
LABEL org.opencontainers.image.title="lognn" \
      org.opencontainers.image.description="Edge-computing offloading decisions from a link-output graph neural network (LOGNN), over HTTP" \
      org.opencontainers.image.version="0.1.0" \
      org.opencontainers.image.licenses="MIT" \
      org.opencontainers.image.base.name="docker.io/library/python:3.11-slim"

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

# tini runs as PID 1: it forwards signals to the service and reaps the fine-tune job processes.
# Its version is the base's Debian release's (DL3008): a pinned Debian revision fails the build
# once the archive moves on, and the base image's tag already fixes the release.
# hadolint ignore=DL3008
RUN apt-get update \
    && apt-get install -y --no-install-recommends tini \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /app

# The CPU wheel first, from PyTorch's CPU index: PyPI's torch would pull a multi-GB CUDA build.
RUN pip install --index-url https://download.pytorch.org/whl/cpu torch==2.13.0

# Every other dependency at the exact version of constraints.txt (the tested set).
COPY constraints.txt pyproject.toml README.md ./
COPY service ./service
COPY clients ./clients
COPY model_store ./model_store
RUN pip install -c constraints.txt . \
    && groupadd --gid 10001 lognn \
    && useradd --create-home --uid 10001 --gid 10001 lognn \
    && rm -rf /app/model_store/jobs \
    && chown -R lognn:lognn /app/model_store

# Bytecode for the standard library and every installed module. The base image ships the
# standard library without its .pyc files, and PYTHONDONTWRITEBYTECODE (like a read-only root)
# keeps a start from saving what it compiled, so each start compiled about 90 modules again
# (about 0.25 s). A file that does not compile (some packages' test data) is left as it is.
RUN python -c "import compileall, sysconfig; compileall.compile_dir(sysconfig.get_paths()['stdlib'], quiet=2, workers=0)"

# numba's kernels, compiled once here into a seed that `lognn serve` copies into an empty
# NUMBA_CACHE_DIR (a pod's emptyDir) before it imports numba: a fresh container then loads
# them (about 0.5 s) instead of compiling them (about 30 s) before it is ready. numba reuses
# them on a CPU of the build host's model; on another it compiles as without the seed. numba
# keys its cache by the source files' paths: -P imports the installed package, as `lognn serve`
# does, not the copy in the working directory.
RUN NUMBA_CACHE_DIR=/app/numba-cache python -P -m service.serving.kernel_cache /app/model_store \
    && chmod -R a+rX /app/numba-cache

# The live store is /app/model_store, named here rather than left to the default (the
# service user's ~/.local/state/lognn/store): writable by the service user, so fine-tuned
# versions can be published; mount a volume there to keep them across containers.
ENV LOGNN_HOST=0.0.0.0 \
    LOGNN_PORT=8000 \
    LOGNN_MODEL_STORE=/app/model_store \
    LOGNN_NUMBA_CACHE_SEED=/app/numba-cache \
    NUMBA_CACHE_DIR=/tmp/numba

# Numeric, so that Kubernetes' runAsNonRoot can verify it without a runAsUser (DL3066).
USER 10001:10001
EXPOSE 8000

# Healthy once the model is loaded and warmed up (/readyz), not merely when the process answers.
HEALTHCHECK --interval=15s --timeout=3s --start-period=60s --retries=3 \
    CMD ["python", "-c", "import os, urllib.request; urllib.request.urlopen(f'http://127.0.0.1:{os.environ.get(\"LOGNN_PORT\", \"8000\")}/readyz', timeout=2)"]

ENTRYPOINT ["/usr/bin/tini", "--"]
CMD ["lognn", "serve"]
