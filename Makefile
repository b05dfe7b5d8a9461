# One set of commands for developers, CI and the README.
PY      ?= python3
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed
PYTEST  := $(BIN)/python -m pytest

.PHONY: venv up test test-slow test-all lint bench clean

$(STAMP): pyproject.toml constraints.txt
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	PLAYWRIGHT_SKIP_BROWSER_DOWNLOAD=1 $(BIN)/pip install -q -c constraints.txt -e '.[test,lint,bench]'
	touch $(STAMP)

venv: $(STAMP)

up: $(STAMP)
	$(BIN)/swarm up

test: $(STAMP)
	$(PYTEST) -m "not slow" -q

test-slow: $(STAMP)
	$(PYTEST) -m "slow" -q || [ $$? -eq 5 ]  # exit 5: no slow test selected

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/mypy

bench: $(STAMP)
	$(BIN)/swarm bench

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .mypy_cache .ruff_cache
