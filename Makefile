# One install path for everything (make, CI, Dockerfile): a venv, pinned by constraints.txt, from the repo's files.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
CHECKPOINT ?= checkpoints/apivot-tiny
HOST ?= 127.0.0.1
PORT ?= 8000

.PHONY: setup test test-fast serve demo openapi bench clean

setup: $(STAMP)

$(STAMP): pyproject.toml client/pyproject.toml constraints.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --disable-pip-version-check -c constraints.txt -e ./client -e '.[dev]'
	touch $@

test: setup
	$(PY) -m pytest -q

test-fast: setup
	$(PY) -m pytest -q -m "not slow"

serve: setup
	$(PY) -m server --checkpoint $(CHECKPOINT) --host $(HOST) --port $(PORT)

demo: setup
	$(PY) scripts/demo.py --checkpoint $(CHECKPOINT)

openapi: setup
	$(PY) -m server openapi --out openapi.yaml

clean:
	rm -rf $(VENV) .pytest_cache
