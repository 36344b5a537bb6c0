# The two commands that matter: `make demo` and `make test`. Both create .venv when missing.
SHELL := /bin/bash
VENV := .venv
PY := $(VENV)/bin/python
BIN := $(VENV)/bin

LINT_DIRS := $(wildcard tubewatch apps backend worker frontend tests benchmarks migrations)

.PHONY: venv venv-browser demo test lint format bench fuzz load lock clean

venv:
	@bash scripts/bootstrap.sh

venv-browser:
	@bash scripts/bootstrap.sh --browser

demo: venv
	$(BIN)/tubewatch demo --keep-running

lint: venv
	$(BIN)/ruff check $(LINT_DIRS)
	$(BIN)/ruff format --check $(LINT_DIRS)
	$(BIN)/mypy tubewatch backend worker frontend apps

format: venv
	$(BIN)/ruff format $(LINT_DIRS)
	$(BIN)/ruff check --fix $(LINT_DIRS)

test: venv-browser lint
	$(BIN)/pytest -q -rs --durations=25

bench: venv
	$(PY) -m benchmarks.run

# The readers under coverage-guided fuzzing (atheris), FUZZ_RUNS inputs (CI runs a sample).
FUZZ_RUNS ?= 1000000
fuzz: venv
	$(PY) -m tests.fuzz.fuzz_readers -atheris_runs=$(FUZZ_RUNS)

# 50 concurrent 25 MB uploads and 5 movers streaming, on both deployments (loopback only).
load: venv
	$(PY) -m tests.load.run_load

# requirements.lock: the server's pinned versions, for the Dockerfile (after a pyproject change).
lock:
	bash scripts/lock.sh

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache
