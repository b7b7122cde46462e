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

.PHONY: install lock test test-fast test-deps train data lint format clean help sweep sweep-grid report dashboard docs docs-img \
        docs-img-show docs-img-quickstart docs-img-coarse-fine docs-img-predict docs-img-report

help:
	@echo "make install  - create .venv and install bev360 with its dev extras, versions from $(CONSTRAINTS) (idempotent)"
	@echo "make lock     - re-resolve $(CONSTRAINTS) from pyproject.toml, all extras (LOCK_ARGS=--upgrade: newest releases)"
	@echo "make test     - run the whole test suite, slow tests included (what CI runs: CI=true bash .ci/run)"
	@echo "make test-fast - the quick loop: every test not marked @pytest.mark.slow (-m \"not slow\")"
	@echo "make train    - generate the synthetic set if missing, train the quickstart, evaluate"
	@echo "make data     - generate the default synthetic dataset into $(DATA_DIR)"
	@echo "make lint     - ruff check + format check + mypy (config: [tool.mypy] in pyproject.toml)"
	@echo "make gpu-check - on one CUDA GPU: smoke trainings, bench of the paper presets, CPU parity (<= 8 min)"
	@echo "make docs     - build the documentation site into site/ (mkdocs --strict, API pages from docstrings)"
	@echo "make docs-img - regenerate the pictures in docs/img (about 2 h on 2 CPU cores: three trainings and make sweep;"
	@echo "                the report screenshot needs Chromium); parts: docs-img-show (seconds), docs-img-predict (~8 min),"
	@echo "                docs-img-quickstart (~17 min), docs-img-coarse-fine (~50 min), docs-img-report (15-45 min)"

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

# The quick loop while editing; `make test` (and CI) still run the slow tests too.
test-fast: install
	$(PY) -m pytest -q -n $(PYTEST_WORKERS) --dist loadfile -m "not slow" $(PYTEST_ARGS)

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

docs: install
	NO_MKDOCS_2_WARNING=1 $(VENV)/bin/mkdocs build --strict -d site

# The pictures in docs/img, each made by the command its page gives (docs/results.md, docs/commands.md). Runs go to
# $(DOCS_IMG_LOGS), so each step finds its own newest run. DOCS_IMG_ARGS is appended to every training (e.g.
# DOCS_IMG_ARGS=debug=smoke DOCS_IMG=/tmp/img checks the chain in minutes without touching docs/img).
DOCS_IMG ?= docs/img
DOCS_IMG_LOGS ?= logs/docs-img
DOCS_IMG_ARGS ?=
DOCS_IMG_STUDY ?= gamma_quick
# held-out frame 370 of the default synthetic set (its test block is frames 336-383)
DOCS_IMG_FRAME ?= 0000000370
newest_run = $$(ls -d $(DOCS_IMG_LOGS)/$(1)/runs/*/ | tail -1)
last_val_picture = $$(ls $(call newest_run,$(1))bev/val_*.png | tail -1)
CHROMIUM ?= $$(command -v chromium || command -v chromium-browser || command -v google-chrome)

docs-img: docs-img-show docs-img-predict docs-img-quickstart docs-img-coarse-fine docs-img-report

docs-img-show: data
	@mkdir -p $(DOCS_IMG)
	$(PY) -m bev360.data show $(DATA_DIR) --index 0 --out $(DOCS_IMG)/synthetic_show.png

docs-img-quickstart: data
	@mkdir -p $(DOCS_IMG)
	$(PY) -m bev360.train experiment=quickstart paths.log_dir=$(DOCS_IMG_LOGS) $(DOCS_IMG_ARGS) task_name=quickstart
	cp "$(call last_val_picture,quickstart)" $(DOCS_IMG)/quickstart_bev.png

docs-img-coarse-fine: data
	@mkdir -p $(DOCS_IMG)
	$(PY) -m bev360.train experiment=quickstart sampler=coarse_fine paths.log_dir=$(DOCS_IMG_LOGS) $(DOCS_IMG_ARGS) \
	  task_name=quickstart_coarse_fine
	cp "$(call last_val_picture,quickstart_coarse_fine)" $(DOCS_IMG)/quickstart_coarse_fine_bev.png

docs-img-predict: data
	@mkdir -p $(DOCS_IMG) $(DOCS_IMG_LOGS)
	$(PY) -m bev360.train experiment=quickstart trainer.max_epochs=4 paths.log_dir=$(DOCS_IMG_LOGS) $(DOCS_IMG_ARGS) \
	  task_name=demo
	rm -rf $(DOCS_IMG_LOGS)/predict
	$(PY) -m bev360.predict ckpt_path=$(call newest_run,demo)checkpoints/last.ckpt \
	  input=$(DATA_DIR)/image/data/$(DOCS_IMG_FRAME).png out=$(DOCS_IMG_LOGS)/predict
	cp $(DOCS_IMG_LOGS)/predict/$(DOCS_IMG_FRAME).png $(DOCS_IMG)/predict.png

docs-img-report: install
	@mkdir -p $(DOCS_IMG) $(DOCS_IMG_LOGS)/optuna
	@test -n "$(CHROMIUM)" || { echo "error: docs-img-report needs Chromium for the screenshot: apt-get install -y chromium" >&2; exit 2; }
	$(PY) -m bev360.train hparams_search=gamma_optuna hydra.sweeper.study_name=$(DOCS_IMG_STUDY) hydra.sweeper.n_trials=4 \
	  hydra.sweeper.storage=sqlite:///$(DOCS_IMG_LOGS)/optuna/$(DOCS_IMG_STUDY).db paths.log_dir=$(DOCS_IMG_LOGS) \
	  $(QUICK_SWEEP) $(DOCS_IMG_ARGS)
	$(PY) -m bev360.report $(DOCS_IMG_LOGS)/optuna/$(DOCS_IMG_STUDY) --study $(DOCS_IMG_STUDY) \
	  --storage sqlite:///$(DOCS_IMG_LOGS)/optuna/$(DOCS_IMG_STUDY).db --out $(DOCS_IMG_LOGS)/$(DOCS_IMG_STUDY).html
	"$(CHROMIUM)" --headless --no-sandbox --disable-gpu --hide-scrollbars --window-size=1400,2000 \
	  --screenshot=$(abspath $(DOCS_IMG))/report.png file://$(abspath $(DOCS_IMG_LOGS))/$(DOCS_IMG_STUDY).html

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache build dist src/*.egg-info
