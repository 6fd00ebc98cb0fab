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

# The inner loop: no real service/ranging processes (marker `system`: tests/system and the daemon runs),
# tests. `make test` (the whole suite) stays the CI gate.
test-fast: $(STAMP)
	$(BIN)/python -m pytest -q -rs -m "not system" -n 2

lint: $(STAMP)
	$(BIN)/ruff check $(LINT_PATHS)
	$(BIN)/ruff format --check $(LINT_PATHS)

bench: $(STAMP)
	$(BIN)/python -m bench.bench_matcher

clean:
	rm -rf $(VENV) build *.egg-info
