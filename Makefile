# Every target bootstraps .venv on first use, so a fresh machine needs no other step.
# What it installs is the lock, requirements-lock.txt: exact versions of every package, torch's
# CPU build included (on a CUDA machine pip takes the CUDA build of the same torch release).
PYTHON ?= python3
VENV ?= .venv
LOCK := requirements-lock.txt
# The torch release that `make lock` locks (pip picks the CPU or CUDA build of it).
TORCH_RELEASE ?= 2.13.0
BIN := $(VENV)/bin
PIP := $(BIN)/python -m pip install -q -c $(LOCK)
ARGS ?=

.PHONY: install lock lock-check train test test-all lint format bench

$(BIN)/.installed: pyproject.toml $(LOCK)
	$(PYTHON) -m venv $(VENV)
	$(PIP) pip setuptools
	$(PIP) torch
	$(PIP) --no-build-isolation -e ".[dev,sweeps,ray]"
	touch $@

install: $(BIN)/.installed

## Refresh the lock: newest versions that pyproject.toml allows, in a fresh env; then the tests.
lock:
	rm -rf .lock-venv
	$(PYTHON) -m venv .lock-venv
	.lock-venv/bin/python -m pip install -q --upgrade pip setuptools
	.lock-venv/bin/python -m pip install -q "torch==$(TORCH_RELEASE)"
	.lock-venv/bin/python -m pip install -q -e ".[dev,sweeps,ray]"
	.lock-venv/bin/python scripts/lock.py write .lock-venv/bin/python > $(LOCK).new
	mv $(LOCK).new $(LOCK)
	rm -rf .lock-venv
	$(MAKE) test

## The lock matches pyproject.toml (CI runs this).
lock-check: install
	$(BIN)/python scripts/lock.py check

## The quickstart: MT-SAC learns three Meta-World tasks in under five minutes on a 2-core CPU.
train: install
	$(BIN)/python recipes/train.py +experiment=quickstart $(ARGS)

## Lint, the lock check and the fast test tier (what CI runs).
test: install
	$(BIN)/python scripts/lock.py check
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/python -m pytest -m "not slow and not gpu" $(ARGS)

## Everything, slow tier included (MT50 construction, torch.compile, longer runs).
test-all: install
	$(BIN)/python -m pytest -m "not gpu" $(ARGS)

lint: install
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

format: install
	$(BIN)/ruff check --fix .
	$(BIN)/ruff format .

bench: install
	$(BIN)/python benchmarks/collect_throughput.py
	$(BIN)/python benchmarks/module_throughput.py
	$(BIN)/python benchmarks/update_throughput.py
