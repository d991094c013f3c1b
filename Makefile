# Quickstart targets work on a fresh machine: they create .venv and install the package into it.
PY ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: quickstart demo test test-slow test-compile test-libero test-lerobot test-compat lint bench install

# constraints.txt pins this machine's versions (the local CPU torch wheel among them) inside pyproject's ranges.
$(STAMP): pyproject.toml constraints.txt
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[dev]' -c constraints.txt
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

test-compile: $(STAMP)
	$(BIN)/python -m pytest -q -m compile

test-libero: $(STAMP)
	$(BIN)/pip install -q -e '.[dev,libero]' -c constraints.txt
	$(BIN)/python -m pytest -q -m libero

# LeRobot datasets both ways with the real lerobot[dataset] 0.6.1 (Python 3.12 side venv made on first use under
# ~/.cache/acot/lerobot-venv by scripts/lerobot_dataset_interop.py; ~5 GB the first time, then ~2 minutes), and
# v2.1 / v2.0 datasets lerobot 0.3.3 writes (Python 3.11 side venv ~/.cache/acot/lerobot033-venv made by
# scripts/lerobot_v2_golden.py; several GB the first time, then ~15 s).
test-lerobot: $(STAMP)
	$(BIN)/python -m pytest -q -m lerobot

# The default suite beside lerobot 0.6.1 (Python 3.12, torch 2.11, transformers 5.5; side venv made on first use
# under ~/.cache/acot/compat-venv), then the LeRobot plugin tests (marker compat): lerobot-train --policy.type=acot.
test-compat: $(STAMP)
	$(BIN)/python scripts/compat_venv.py

bench: $(STAMP)
	$(BIN)/python benchmarks/latency.py
