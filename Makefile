# One set of commands for developers, CI and the README.
PY      ?= python3
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed
PYTEST  := $(BIN)/python -m pytest
# Byte-compile the project before running it: every agent, sim, router and coordinator
# process imports it, and where PYTHONDONTWRITEBYTECODE is set (as in some CI images)
# each would compile it again (0.1 s of CPU a process: 7 s for a 64-drone swarm).
PYC     := $(BIN)/python -m compileall -q agent protocol sim coordinator dashboard faults bench >/dev/null

.PHONY: venv up test test-slow lint bench figures dist clean

$(STAMP): pyproject.toml constraints.txt
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -c constraints.txt setuptools  # >= 77: builds the wheel offline
	PLAYWRIGHT_SKIP_BROWSER_DOWNLOAD=1 $(BIN)/pip install -q -c constraints.txt -e '.[test,lint,bench]'
	touch $(STAMP)

venv: $(STAMP)

up: $(STAMP)
	$(PYC)
	$(BIN)/swarm up

test: $(STAMP)
	$(PYC)
	$(PYTEST) -m "not slow" -q

test-slow: $(STAMP)
	$(PYC)
	$(PYTEST) -m "slow" -q || [ $$? -eq 5 ]  # exit 5: no slow test selected

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/mypy

# the full bench (about 30 min on 2 cores); writes its report to docs/benchmarks.md
bench: $(STAMP)
	$(PYC)
	$(BIN)/swarm bench --markdown docs/benchmarks.md

# every figure in docs/img from the current code: the fast simulator's paper-4 and paper-8,
# and the dashboard during a real run (headless /usr/bin/chromium)
figures: $(STAMP)
	$(PYC)
	$(BIN)/python -m bench.figures docs/img

# the product's wheel in dist/, built offline with the pinned setuptools
dist: $(STAMP)
	$(BIN)/pip wheel . --no-deps --no-build-isolation --no-index -q -w dist

clean:
	rm -rf $(VENV) build dist *.egg-info .pytest_cache .mypy_cache .ruff_cache .hypothesis
	find agent protocol sim coordinator dashboard faults bench tests -name __pycache__ -prune -exec rm -rf {} +
