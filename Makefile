# One install path for everything (make, CI, Dockerfile): a venv, pinned by constraints.txt, from the repo's files.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
CHECKPOINT ?= checkpoints/apivot-tiny
ALSO_SERVE ?= text-tiny=checkpoints/text-tiny
HOST ?= 127.0.0.1
PORT ?= 8000

.PHONY: setup test test-slow serve demo tiny-checkpoints results openapi clean

setup: $(STAMP)

$(STAMP): pyproject.toml client/pyproject.toml constraints.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --disable-pip-version-check -c constraints.txt -e ./client -e '.[dev,ray]'
	touch $@

# The suite (under 10 minutes on 2 cores); the checks marked slow (full-width 8B layers, data-parallel training,
# compiled steps, resume trajectories: minutes each) run in test-slow, and CI runs both.
test: setup
	$(PY) -m pytest -q -m "not slow"

test-slow: setup
	$(PY) -m pytest -q -m slow

# The default planner first; text-tiny (the text-finetuning baseline) beside it, chosen per request by `planner`
# (ALSO_SERVE= serves CHECKPOINT alone).
serve: setup
	$(PY) -m server --checkpoint $(CHECKPOINT) $(addprefix --checkpoint ,$(ALSO_SERVE)) --host $(HOST) --port $(PORT)

demo: setup
	$(PY) scripts/demo.py --checkpoint $(CHECKPOINT)

# Retrain checkpoints/{tiny-base,apivot-tiny,text-tiny} from scratch (data generation included): configs/tiny/.
tiny-checkpoints: setup
	$(PY) scripts/make_tiny_checkpoints.py

# Every closed-loop number in docs/results.md and docs/baselines.md (resumable; hours on 2 cores).
results: setup
	$(PY) scripts/results_report.py

openapi: setup
	$(PY) -m server openapi --out openapi.yaml

clean:
	rm -rf $(VENV) .pytest_cache
