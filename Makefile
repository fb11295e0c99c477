# opi-runner: every target that needs the environment depends on `install`,
# so `make run` and `make test` work on a fresh clone with no step before them.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
TORCH_VERSION := 2.13.0
SCALE ?= small
# Extra Hydra overrides for reproduce-table1, e.g. OVERRIDES='hydra/launcher=joblib device=cuda'
OVERRIDES ?=
PYTEST_ARGS ?=

.PHONY: install run test lint bench ui clean help reproduce-fig3 reproduce-table1 report-table1 reproduce-fig5 report-fig5 blocks-world-budget

help:
	@echo "make install   create .venv (CPU torch $(TORCH_VERSION) first), install opi-runner[dev]"
	@echo "make run       the default job: blocks world, decision tree, collect -> partition -> plan"
	@echo "make test      ruff (lint + format check), then the whole test suite"
	@echo "make lint      ruff check and ruff format --check only"
	@echo "make bench     environment, classifier and DQN throughput"
	@echo "make ui        MLflow UI on http://127.0.0.1:5000 over ./mlflow.db"
	@echo "make reproduce-fig3 SCALE=smoke|small|paper   Figure 3 (blocks world, online OPI) into results/"
	@echo "make reproduce-table1 SCALE=...   Table 1 multiruns, then results/table1.{md,csv,tex}"
	@echo "make report-table1 SCALE=...      rebuild the Table 1 files from the MLflow store only"
	@echo "make reproduce-fig5 SCALE=...     Figure 5 grids, then results/fig5.{csv,png}"
	@echo "make blocks-world-budget          random-experience budget vs exact partition, results/blocks_world_budget.*"

install: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --upgrade --quiet pip
	# No torch yet -> the CPU wheel, so that the open `torch` requirement pulls no CUDA build.
	$(PY) -c "import torch" 2>/dev/null || $(PY) -m pip install --quiet torch==$(TORCH_VERSION)
	$(PY) -m pip install --quiet -e ".[dev]"
	touch $(STAMP)

run: install
	$(PY) run.py

# Lint first: a lint or formatting error fails `make test`, and so CI.
lint: install
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

test: install lint
	$(PY) -m pytest -n 2 $(PYTEST_ARGS)

bench: install
	$(PY) bench/bench_envs.py
	$(PY) bench/bench_opi.py
	$(PY) bench/bench_drn.py
	$(PY) bench/bench_dqn.py
	$(PY) bench/bench_startup.py --baseline 3f828ea
	$(PY) -m opi_runner.pipeline.fig3 --scale paper --out .cache/bench-fig3

ui: install
	$(VENV)/bin/mlflow ui --backend-store-uri sqlite:///$(CURDIR)/mlflow.db --host 127.0.0.1 --port 5000

# Table 1: 10 pairs x 3 methods x trials (10 at paper scale); resumable; a GPU job beyond smoke.
reproduce-table1: install
	$(PY) -m opi_runner.pipeline.table1 run --scale $(SCALE) --out results $(OVERRIDES)

report-table1: install
	$(PY) -m opi_runner.pipeline.table1 report --scale $(SCALE) --out results

# Figure 5: T_a x T_c grids (small: 2-puck stacking with mixed experience; paper: 3 tasks, DQN).
reproduce-fig5: install
	$(PY) -m opi_runner.pipeline.fig5 run --scale $(SCALE) --out results $(OVERRIDES)

report-fig5: install
	$(PY) -m opi_runner.pipeline.fig5 report --scale $(SCALE) --out results

reproduce-fig3: install
	$(PY) -m opi_runner.pipeline.fig3 --scale $(SCALE) --out results

# Blocks world: how many uniform random steps OPI needs to find the exact minimal partition.
blocks-world-budget: install
	$(PY) scripts/blocks_world_budget.py --steps 3000 5000 7500 10000 15000 --seeds 0 1 2 3 4

clean:
	rm -rf outputs multirun .cache .pytest_cache
