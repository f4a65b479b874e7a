# Every target bootstraps .venv itself, so a fresh clone needs only `make serve` or `make test`.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: serve test install bench-quality bench-http bench-paper clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	# torch is pinned to 2.13.0 in pyproject.toml; pip takes the CPU wheel from the local
	# wheel directory when one is configured, instead of a multi-GB CUDA build.
	$(BIN)/pip install --quiet -e '.[dev]'
	touch $(STAMP)

install: $(STAMP)

serve: $(STAMP)
	$(BIN)/lognn serve

test: $(STAMP)
	$(BIN)/python -m pytest

bench-quality: $(STAMP)
	$(BIN)/lognn bench quality

bench-http: $(STAMP)
	$(BIN)/lognn bench http

bench-paper: $(STAMP)
	$(BIN)/lognn bench paper

clean:
	rm -rf $(VENV) .pytest_cache
