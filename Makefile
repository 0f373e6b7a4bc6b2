# Two commands for a fresh machine: `make demo` and `make test`.
# Each creates .venv with python3 -m venv and installs the project into it first.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test test-unit test-system lint compose-test bench venv clean

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test]'
	touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(BIN)/cohaptic demo

# Both tiers: tests/unit (pure, seconds) and tests/system (processes, sockets, browser).
test: $(STAMP)
	$(BIN)/python -m pytest -q

test-unit: $(STAMP)
	$(BIN)/python -m pytest -q tests/unit

test-system: $(STAMP)
	$(BIN)/python -m pytest -q tests/system

# The layers and the absence of import circles (contracts in pyproject.toml).
lint: $(STAMP)
	$(BIN)/lint-imports --no-cache

# The compose demo in real containers, checked through its ports (docs/docker.md); root.
compose-test: $(STAMP)
	PY=$(BIN)/python bash docker/compose-test.sh

bench: $(STAMP)
	$(BIN)/python -m bench

clean:
	rm -rf $(VENV) out bench/results
