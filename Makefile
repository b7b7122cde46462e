# bev360 — every target installs what it needs into .venv first.
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
PIP := $(VENV)/bin/pip
STAMP := $(VENV)/.installed
# torch first, then everything else, from the lock (`make lock`); keep TORCH_PIN equal to requirements/torch.txt
TORCH_PIN := torch==2.14.1 torchvision==0.29.1
CONSTRAINTS := requirements/constraints.txt
LOCK_ARGS ?=
DATA_DIR ?= data/synthetic
FRAMES ?= 480
SEED ?= 0
PYTEST_ARGS ?=
# test processes (pytest-xdist; one file stays on one process, so module and session fixtures are shared within it)
PYTEST_WORKERS ?= 2
# Sweeps (see README "Sweeps and dashboards"). `make sweep`: the quickstart at 192 × 384, 3 epochs, no test;
# conf/hparams_search/gamma_optuna.yaml enqueues γ = 0, 5, 2, 1 first (raise SWEEP_TRIALS to let TPE go on from there).
SAMPLER ?= dense
BACKBONE ?= resnet18
GRID_ARGS ?=
STUDY ?= gamma_quick
SWEEP_TRIALS ?= 4
SWEEP_WORKERS ?= 1
SWEEP_ARGS ?=
STORAGE ?= sqlite:///logs/optuna/$(STUDY).db
QUICK_SWEEP ?= trainer.max_epochs=3 'data.image_size=[192,384]' test=false
RUNS ?= logs

.PHONY: install lock test test-deps train data lint format clean help sweep sweep-grid report dashboard

help:
	@echo "make install  - create .venv and install bev360 with its dev extras, versions from $(CONSTRAINTS) (idempotent)"
	@echo "make lock     - re-resolve $(CONSTRAINTS) from pyproject.toml, all extras (LOCK_ARGS=--upgrade: newest releases)"
	@echo "make test     - run the test suite"
	@echo "make train    - generate the synthetic set if missing, train the quickstart, evaluate"
	@echo "make data     - generate the default synthetic dataset into $(DATA_DIR)"
	@echo "make lint     - ruff check + format check + mypy (config: [tool.mypy] in pyproject.toml)"
	@echo "make gpu-check - on one CUDA GPU: smoke trainings, bench of the paper presets, CPU parity (<= 8 min)"

$(VENV)/bin/python:
	$(PYTHON) -m venv $(VENV)
	$(PIP) install -q --upgrade pip

# The CUDA build of torch alone is ~5.5 GB in .venv; pip's cache would hold a second copy of every wheel, so it is
# off (PIP_NO_CACHE_DIR). Too little free space for a first install stops here with the figure, not halfway through.
NEED_FREE_GB ?= 8
export PIP_NO_CACHE_DIR := 1

# $(wildcard): a copy of the Makefile without the lock beside it (tests/test_makefile.py) still makes the stamp.
$(STAMP): pyproject.toml $(wildcard $(CONSTRAINTS)) | $(VENV)/bin/python
	@free=$$(df -Pk $(VENV) | awk 'NR==2 {print int($$4 / 1048576)}'); \
	if [ "$$free" -lt $(NEED_FREE_GB) ] && ! $(PY) -c "import torch" 2>/dev/null; then \
	  echo "error: $$free GB free on the disk of $(VENV); installing torch and the other dependencies needs about" \
	       "$(NEED_FREE_GB) GB. Free some space (e.g. rm -rf ~/.cache/pip) or set NEED_FREE_GB=0 to try anyway." >&2; \
	  exit 1; \
	fi
	$(PIP) install -q $(TORCH_PIN) -c $(CONSTRAINTS) && lock="-c $(CONSTRAINTS)" || { \
	  echo "warning: $(TORCH_PIN) does not install here (the lock is for Linux x86_64, Python 3.11): installing the" \
	       "newest torch<2.15 and the other dependencies without $(CONSTRAINTS)" >&2; \
	  $(PIP) install -q "torch<2.15" "torchvision<0.30" || exit 1; lock=""; }; \
	$(PIP) install -q -e ".[dev]" $$lock --config-settings editable_mode=compat
	@touch $(STAMP)

install: $(STAMP)

# The lock: pyproject.toml with every extra, resolved for Linux x86_64 and Python 3.11 around requirements/torch.txt.
# Pins already in it are kept while they still fit (so a new extra only adds lines); LOCK_ARGS=--upgrade moves every
# package to its newest release. Needs only uv, not an install: a pyproject.toml the old lock no longer fits still locks.
$(VENV)/bin/uv: | $(VENV)/bin/python
	$(PIP) install -q uv -c $(CONSTRAINTS)

lock: $(VENV)/bin/uv
	$(VENV)/bin/uv pip compile -q pyproject.toml --all-extras -c requirements/torch.txt --python-version 3.11 \
	  --python-platform x86_64-manylinux_2_28 $(LOCK_ARGS) -o $(CONSTRAINTS)
	@echo "$(CONSTRAINTS): $$(grep -c '==' $(CONSTRAINTS)) pinned packages; make install installs them"

# System packages the tests drive for real: headless Chromium (report page) and PostgreSQL 15 (multi-worker
# Optuna studies). Installed from Debian's packages when missing; skipped where apt-get is unavailable.
test-deps:
	@need=""; \
	command -v chromium >/dev/null 2>&1 || need="$$need chromium"; \
	ls /usr/lib/postgresql/*/bin/initdb >/dev/null 2>&1 || need="$$need postgresql"; \
	if [ -n "$$need" ]; then \
	  if command -v apt-get >/dev/null 2>&1 && [ "$$(id -u)" = 0 ]; then \
	    echo "installing:$$need"; \
	    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $$need >/dev/null) \
	      || echo "warning: could not install$$need; the tests that need them will be skipped"; \
	  else echo "warning:$$need missing and apt-get unavailable; the tests that need them will be skipped"; fi; \
	fi

test: install test-deps
	$(PY) -m pytest -q -n $(PYTEST_WORKERS) --dist loadfile $(PYTEST_ARGS)

data: install
	$(PY) -m bev360.data synth --out $(DATA_DIR) --frames $(FRAMES) --seed $(SEED) --if-missing

train: install
	$(PY) -m bev360.train experiment=quickstart

# Refuses (exit 2) without CUDA; writes logs/gpu_check/gpu_check.json (README "GPU check").
gpu-check: install
	$(PY) -m bev360.gpu_check

sweep-grid: install
	$(PY) -m bev360.train --config-dir sweeps --config-name gamma_grid sampler=$(SAMPLER) backbone=$(BACKBONE) $(GRID_ARGS)

sweep: install
	$(PY) -m bev360.train hparams_search=gamma_optuna hydra.sweeper.study_name=$(STUDY) hydra.sweeper.n_trials=$(SWEEP_TRIALS) hydra.sweeper.workers=$(SWEEP_WORKERS) hydra.sweeper.storage=$(STORAGE) $(QUICK_SWEEP) $(SWEEP_ARGS)

report: install
	$(PY) -m bev360.report $(RUNS) --out reports/index.html

dashboard: install
	$(PY) -m bev360.study.dashboard --storage '$(STORAGE)'

lint: install
	$(VENV)/bin/ruff check src tests
	$(VENV)/bin/ruff format --check src tests
	$(VENV)/bin/mypy

format: install
	$(VENV)/bin/ruff format src tests
	$(VENV)/bin/ruff check --fix src tests

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache build dist src/*.egg-info
