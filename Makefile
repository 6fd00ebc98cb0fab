# Every target does its own set-up: a fresh clone needs only python3 (>= 3.11) and make.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
LINT_PATHS := service calibration_tables firmware_link tests bench

.PHONY: demo test test-fast lint bench venv clean arm64-check

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test]'
	touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(BIN)/ranging serve --demo

# Bytecode is cached even where PYTHONDONTWRITEBYTECODE is set: without it every run rewrites and
# compiles the test modules again (~5 s of CPU a worker) and every `ranging` process the tests
# start compiles the project's modules (~0.15 s each, ~200 of them).
TEST_ENV := PYTHONDONTWRITEBYTECODE=

# pytest-xdist workers. The tests use free ports and their own temporary folders, so they run side
# by side and beside `make demo`; the modules sharing a module-scoped fixture, and the
# `xdist_group`s, each run on one worker. The whole suite runs on two (one a core): its system tests
# run the real daemon in real time (a replay must process every recorded pair at 30 fps), and with a
# third worker on two cores two of five idle runs here had a test fail (one such a replay losing
# pairs, before a fix of the daemon's first pair; README, Quick start: the figures). The inner loop has no such test and runs on three: a third of its time is waiting,
# which the third worker fills.
JOBS ?= 2
FAST_JOBS ?= 3

# The whole suite, the CI gate (.ci/run), on both cores.
test: $(STAMP)
	$(TEST_ENV) $(BIN)/python -m pytest -q -rfEs -n $(JOBS) --dist loadgroup

# The inner loop, on both cores: everything but the tests that start real processes (marker
# `system`) and the accuracy sweeps over many rendered rigs (marker `slow`); `make test` runs those.
test-fast: $(STAMP)
	$(TEST_ENV) $(BIN)/python -m pytest -q -rfEs -m "not system and not slow" -n $(FAST_JOBS) --dist loadgroup

lint: $(STAMP)
	$(BIN)/ruff check $(LINT_PATHS)
	$(BIN)/ruff format --check $(LINT_PATHS)

bench: $(STAMP)
	$(BIN)/python -m bench.bench_matcher

# aarch64, emulated (qemu-user + proot, no root needed once the host tools are there): an arm64
# Debian root cached in ~/.cache/ranging, the project installed there as above, its unit tests
# for the matcher and wire formats, `ranging evaluate` against this host's figures, the demo
# watched by `ranging listen`. About 1.5 h the first time, ~5 min after (cached). By hand, not CI.
arm64-check: $(STAMP)
	HOST_PYTHON=$(abspath $(BIN)/python) deploy/arm64/check.sh

clean:
	rm -rf $(VENV) build *.egg-info
