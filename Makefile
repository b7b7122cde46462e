# bev360 — every target installs what it needs into .venv first.
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
PIP := $(VENV)/bin/pip
STAMP := $(VENV)/.installed
TORCH_PIN := torch==2.14.1 torchvision==0.29.1
DATA_DIR ?= data/synthetic
FRAMES ?= 480
SEED ?= 0
PYTEST_ARGS ?=

.PHONY: install test train data lint format clean help

help:
	@echo "make install  - create .venv and install bev360 with its dev extras (idempotent)"
	@echo "make test     - run the test suite"
	@echo "make train    - generate the synthetic set if missing, train the quickstart, evaluate"
	@echo "make data     - generate the default synthetic dataset into $(DATA_DIR)"
	@echo "make lint     - ruff check + format check"

$(VENV)/bin/python:
	$(PYTHON) -m venv $(VENV)
	$(PIP) install -q --upgrade pip

$(STAMP): pyproject.toml | $(VENV)/bin/python
	$(PIP) install -q $(TORCH_PIN) || $(PIP) install -q "torch<2.15" "torchvision<0.30"
	$(PIP) install -q -e ".[dev]"
	@touch $(STAMP)

install: $(STAMP)

test: install
	$(PY) -m pytest -q $(PYTEST_ARGS)

data: install
	$(PY) -m bev360.data synth --out $(DATA_DIR) --frames $(FRAMES) --seed $(SEED) --if-missing

train: install
	$(PY) -m bev360.train experiment=quickstart

lint: install
	$(VENV)/bin/ruff check src tests
	$(VENV)/bin/ruff format --check src tests

format: install
	$(VENV)/bin/ruff format src tests
	$(VENV)/bin/ruff check --fix src tests

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache build dist src/*.egg-info
