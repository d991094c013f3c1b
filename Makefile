# Quickstart targets work on a fresh machine: they create .venv and install the package into it.
PY ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: quickstart demo test test-slow test-libero lint bench install

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[dev]'
	touch $(STAMP)

install: $(STAMP)

quickstart: $(STAMP)
	$(BIN)/acot quickstart

demo: $(STAMP)
	$(BIN)/acot demo

test: $(STAMP)
	$(BIN)/ruff check src tests benchmarks
	$(BIN)/python -m pytest -q

test-slow: $(STAMP)
	$(BIN)/python -m pytest -q -m slow

test-libero: $(STAMP)
	$(BIN)/pip install -q -e '.[dev,libero]'
	$(BIN)/python -m pytest -q -m libero

bench: $(STAMP)
	$(BIN)/python benchmarks/latency.py
