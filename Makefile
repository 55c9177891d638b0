# MCAN front door. `make help` lists the targets.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
ARGS   ?=

.DEFAULT_GOAL := help
.PHONY: help install run test test-all bench sweep sweep-grid reproduce tune lint clean ui screenshots compare

help:  ## list the targets
	@grep -E '^[a-zA-Z_-]+:.*?## ' $(MAKEFILE_LIST) | awk 'BEGIN {FS = ":.*?## "}; {printf "  make %-12s %s\n", $$1, $$2}'

$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -c constraints.txt -e '.[dev,oracle]'
	touch $(STAMP)

install: $(STAMP)  ## create .venv and install the project with its pinned dependencies

run: $(STAMP)  ## main job on the embedded offline default (extra Hydra overrides: ARGS='...')
	$(PY) -m pipeline $(ARGS)

test: $(STAMP)  ## the test suite without the slow tests, two at a time (pytest-xdist)
	$(PY) -m pytest -m "not slow" -q -n 2 $(ARGS)

test-all: $(STAMP)  ## every test, slow ones included
	$(PY) -m pytest -q $(ARGS)

bench: $(STAMP)  ## benchmarks: tracker, simulator, GA, logging, parallel/Ray -> outputs/bench/*.json
	$(PY) bench/bench_core.py
	@for b in bench/bench_csn.py bench/bench_logging.py bench/bench_pb.py bench/bench_ga.py bench/bench_parallel.py bench/bench_tracking.py; do \
	  if [ -f $$b ]; then echo; echo "== $$b"; $(PY) $$b || exit 1; fi; done
	@echo; echo "== summary"; $(PY) bench/summary.py

sweep: $(STAMP)  ## Optuna sweep over network parameters (minimises multiscale ATE/m)
	$(PY) -m pipeline --multirun experiment=optuna_sweep $(ARGS)

sweep-grid: $(STAMP)  ## grid sweep with Hydra's basic sweeper
	$(PY) -m pipeline --multirun experiment=grid_sweep $(ARGS)

reproduce: $(STAMP)  ## the paper's Table I protocol on the paper's drives and KITTI
	$(PY) -m pipeline experiment=reproduce $(ARGS)

tune: $(STAMP)  ## genetic-algorithm tuning of the ring and the sheets
	$(PY) -m pipeline experiment=tune $(ARGS)

ui: $(STAMP)  ## MLflow UI of the tracking store on 127.0.0.1:5000; prints the URL of its runs table (ARGS='--port 5001 tracking.uri=...')
	$(PY) -m pipeline.records.mlflow_store ui $(ARGS)

screenshots: $(STAMP)  ## render a demo recording in Rerun's web viewer (headless Chromium) -> docs/rerun_layout.png, docs/rerun_layout_light.png
	$(PY) -m pipeline.logs.screenshots --docs $(ARGS)

compare: $(STAMP)  ## runs side by side in Rerun: A=<run folder> B=<run folder> [DRIVE=<name>] [OUT=outputs/compare.rrd] (more runs: ARGS=...)
	$(PY) -m pipeline.logs compare $(A) $(B) $(ARGS) $(if $(DRIVE),--drive '$(DRIVE)') -o '$(or $(OUT),outputs/compare.rrd)'

lint: $(STAMP)  ## ruff and mypy
	$(VENV)/bin/ruff check mcan pipeline tests bench hydra_plugins
	$(VENV)/bin/mypy

clean:  ## remove the virtual environment, caches and outputs
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache *.egg-info
	find outputs -mindepth 1 ! -name .gitkeep -exec rm -rf {} +
	find . -name __pycache__ -type d -prune -exec rm -rf {} +
