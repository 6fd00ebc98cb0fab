# Every target does its own set-up: a fresh clone needs only python3 (>= 3.11) and make.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
LINT_PATHS := service calibration_tables firmware_link tests bench

.PHONY: demo test test-fast lint bench venv clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test]'
	touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(BIN)/ranging serve --demo

test: $(STAMP)
	$(BIN)/python -m pytest -q -rs

# The inner loop, on both cores: everything but the tests that start real processes (marker
# `system`). `make test` (the whole suite, one process) stays the CI gate.
test-fast: $(STAMP)
	$(BIN)/python -m pytest -q -rs -m "not system" -n 2

lint: $(STAMP)
	$(BIN)/ruff check $(LINT_PATHS)
	$(BIN)/ruff format --check $(LINT_PATHS)

bench: $(STAMP)
	$(BIN)/python -m bench.bench_matcher

clean:
	rm -rf $(VENV) build *.egg-info
