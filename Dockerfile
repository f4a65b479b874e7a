# The LOGNN allocation service on CPU torch, serving the model store baked into the image.
#   docker build -t lognn .
#   docker run -p 8000:8000 lognn
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

WORKDIR /app

# The CPU wheel first, from PyTorch's CPU index: PyPI's torch would pull a multi-GB CUDA build.
RUN pip install --index-url https://download.pytorch.org/whl/cpu torch==2.13.0

COPY pyproject.toml README.md ./
COPY service ./service
COPY clients ./clients
COPY model_store ./model_store
RUN pip install . \
    && useradd --create-home --uid 10001 lognn \
    && rm -rf /app/model_store/jobs \
    && chown -R lognn:lognn /app/model_store

# The store lives in /app/model_store (writable by the service user, so fine-tuned
# versions can be published); mount a volume there to keep them across containers.
ENV LOGNN_HOST=0.0.0.0 \
    LOGNN_PORT=8000 \
    LOGNN_MODEL_STORE=/app/model_store

USER lognn
EXPOSE 8000

HEALTHCHECK --interval=15s --timeout=3s --start-period=30s --retries=3 \
    CMD python -c "import os, urllib.request; urllib.request.urlopen(f'http://127.0.0.1:{os.environ.get(\"LOGNN_PORT\", \"8000\")}/healthz', timeout=2)"

CMD ["lognn", "serve"]
