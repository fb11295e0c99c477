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
# The MLflow store the reproduce-* multiruns write and the report-* targets read.
TRACKING_URI ?= sqlite:///$(CURDIR)/mlflow.db
# Where the reports write: results/<experiment>/ (table1-small, fig5-smoke, ...), one folder per
# scale, unless OUT=DIR. A report reads the store's finished runs and the run archive committed
# beside its results (<folder>/runs/<experiment>.jsonl), and writes their union back: a store lives in one
# checkout, the archive carries a table's runs from one checkout or machine to the next. A report
# never replaces a committed file with other content unless FORCE=1 (docs/reproducibility.md).
OUT ?=
FORCE ?=
# Without SCALE on the command line a reproduce-* says what it would run and asks first (YES=1:
# start without asking; with no terminal it stops); with SCALE it says so and starts.
YES ?=
# What every reproduce-* multirun gets: the experiment <report>-<scale> in that store, run from a
# frozen snapshot of HEAD, or of FROZEN_COMMIT=<commit> to resume a run begun there
# (scripts/frozen.sh): edits made meanwhile cannot reach its jobs; the store stays this checkout's.
FROZEN_MULTIRUN = scripts/frozen.sh $(CURDIR)/$(PY) run.py -m tracking.uri=$(TRACKING_URI)
REPORT = $(PY) -m opi_runner.reports.$(1) --scale $(SCALE) $(if $(OUT),--out $(OUT)) $(if $(FORCE),--force) --tracking-uri $(TRACKING_URI)
PLAN = $(PY) -m opi_runner.reports.plan $(1) --scale $(SCALE) --make '$(2)' $(if $(filter file default,$(origin SCALE)),$(if $(YES),,--ask))

.PHONY: install run test test-cluster lint bench ui clean help reproduce-fig3 reproduce-table1 report-table1 reproduce-fig5 report-fig5 reproduce-precision report-precision reproduce-sources report-sources blocks-world-budget

help:
	@echo "make install   create .venv (CPU torch $(TORCH_VERSION) first), install opi-runner[dev]"
	@echo "make run       the default job: blocks world, decision tree, collect -> partition -> plan"
	@echo "make test      ruff (lint + format check), then the whole test suite"
	@echo "make test-cluster  sweeps on a real one-node SLURM (with accounting) and on Ray; root, apt-get"
	@echo "make lint      ruff check and ruff format --check only"
	@echo "make bench     environment, classifier and DQN throughput"
	@echo "make ui        MLflow UI on http://127.0.0.1:5000 over ./mlflow.db (PORT=5055: another port)"
	@echo "make reproduce-fig3 SCALE=smoke|small|paper   Figure 3 (blocks world, online OPI) into results/fig3-<scale>/"
	@echo "make reproduce-fig3 SCALE=... FIG3=wolfe      the same with failures 0.2: split test vs paper's rule"
	@echo "make reproduce-table1 SCALE=...   Table 1 multiruns, then results/table1-<scale>/table1.{md,csv,tex}"
	@echo "make report-table1 SCALE=...      rebuild the Table 1 files from the store and the folder's runs/ (no job runs)"
	@echo "make reproduce-fig5 SCALE=...     Figure 5 grids, then results/fig5-<scale>/fig5.{csv,md,png}"
	@echo "make report-fig5 SCALE=...        rebuild the Figure 5 files from the store and the folder's runs/ (no job runs)"
	@echo "make reproduce-precision SCALE=... the DQN in float32 and bfloat16, same seeds, results/precision-<scale>/"
	@echo "make report-precision SCALE=...   rebuild the precision files from the store and the folder's runs/"
	@echo "make reproduce-sources SCALE=...   OPI's sources (3-puck tasks, 2-puck stacking) and their ceilings, results/sources-<scale>/"
	@echo "make report-sources SCALE=...      rebuild the sources table from the store and the folder's runs/"
	@echo "make blocks-world-budget          random-experience budget vs exact partition, results/blocks-world-budget/"
	@echo "  reproduce-* without SCALE: says what SCALE=small runs and asks (YES=1 starts it); reports: FORCE=1, OUT=DIR"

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

# Scheduler tests: a one-node SLURM with accounting on localhost (scripts/cluster/slurm.sh
# installs slurm-wlm, slurmdbd, munge, mariadb-server with apt-get when missing: root), then Ray
# in its own venv: the `ray` extra downgrades cloudpickle (<3) and joblib (<1.6), which must
# not land in .venv. Every daemon is stopped again; the target fails if one is left.
RAY_VENV := .venv-ray
RAY_STAMP := $(RAY_VENV)/.installed

$(RAY_STAMP): pyproject.toml
	test -x $(RAY_VENV)/bin/python || $(PYTHON) -m venv $(RAY_VENV)
	$(RAY_VENV)/bin/python -m pip install --upgrade --quiet pip
	$(RAY_VENV)/bin/python -c "import torch" 2>/dev/null || $(RAY_VENV)/bin/python -m pip install --quiet torch==$(TORCH_VERSION)
	$(RAY_VENV)/bin/python -m pip install --quiet -e ".[ray,dev]"
	touch $(RAY_STAMP)

test-cluster: install $(RAY_STAMP)
	PY=$(PY) RAY_PY=$(RAY_VENV)/bin/python bash scripts/cluster/test.sh $(PYTEST_ARGS)

bench: install
	$(PY) bench/bench_envs.py
	$(PY) bench/bench_opi.py
	$(PY) bench/bench_drn.py
	$(PY) bench/bench_dqn.py --precision bfloat16
	$(PY) bench/bench_startup.py --baseline 3f828ea
	time $(PY) run.py -m +experiment=fig3 +sweep=fig3_paper tracking.enabled=false cache_dir=$$(mktemp -d) >/dev/null

# make ui PORT=5055 when 5000 is taken.
PORT ?= 5000
ui: install
	$(VENV)/bin/mlflow ui --backend-store-uri sqlite:///$(CURDIR)/mlflow.db --host 127.0.0.1 --port $(PORT)

# The grids are multirun_templates/sweep/<report>_<scale>*.yaml; a rerun skips finished jobs
# (resume) and reuses cached stages. A failing multirun still writes the report, then fails.
# Table 1: 10 pairs x 3 methods x trials (10 at paper scale); a GPU job beyond smoke.
reproduce-table1: install
	@$(call PLAN,table1,$@)
	$(FROZEN_MULTIRUN) +sweep=table1_$(SCALE) tracking.experiment=table1-$(SCALE) $(OVERRIDES); \
	status=$$?; $(call REPORT,table1) && exit $$status

report-table1: install
	$(call REPORT,table1)

# Figure 5: T_a x T_c grids on the 3 tasks with DQN experience (small: the two panels; paper: the
# full grid).
reproduce-fig5: install
	@$(call PLAN,fig5,$@)
	status=0; for t in $(basename $(notdir $(wildcard multirun_templates/sweep/fig5_$(SCALE)*.yaml))); do \
	  $(FROZEN_MULTIRUN) +sweep=$$t tracking.experiment=fig5-$(SCALE) $(OVERRIDES) || status=1; done; \
	$(call REPORT,fig5) && exit $$status

report-fig5: install
	$(call REPORT,fig5)

# The DQN's learning in float32 against mixed precision (collect.dqn.precision=bfloat16).
reproduce-precision: install
	@$(call PLAN,precision,$@)
	$(FROZEN_MULTIRUN) +sweep=precision_$(SCALE) tracking.experiment=precision-$(SCALE) $(OVERRIDES); \
	status=$$?; $(call REPORT,precision) && exit $$status

report-precision: install
	$(call REPORT,precision)

# OPI's sources job by job (converged, ARI against the minimal homomorphism, the key diagnosis,
# planning) beside each dataset's planning ceiling (docs/abstraction.md).
reproduce-sources: install
	@$(call PLAN,sources,$@)
	status=0; for t in $(basename $(notdir $(wildcard multirun_templates/sweep/sources_$(SCALE)*.yaml))); do \
	  $(FROZEN_MULTIRUN) +sweep=$$t tracking.experiment=sources-$(SCALE) $(OVERRIDES) || status=1; done; \
	$(call REPORT,sources) && exit $$status

report-sources: install
	$(call REPORT,sources)

# Figure 3: 100 online runs (python run.py env=blocks_world +experiment=fig3 seed=i each).
# FIG3=wolfe: Wolfe's setting (moves fail w.p. 0.2), split test and the paper's rule, results/fig3_wolfe-<scale>/
FIG3_NAME = fig3$(if $(FIG3),_$(FIG3))
reproduce-fig3: install
	@$(call PLAN,$(FIG3_NAME),$@$(if $(FIG3), FIG3=$(FIG3)))
	$(FROZEN_MULTIRUN) +experiment=$(FIG3_NAME) +sweep=$(FIG3_NAME)_$(SCALE) tracking.experiment=$(FIG3_NAME)-$(SCALE) $(OVERRIDES); \
	status=$$?; $(call REPORT,fig3) --name $(FIG3_NAME) && exit $$status

# Blocks world: how many uniform random steps OPI needs to find the exact minimal partition.
blocks-world-budget: install
	$(PY) scripts/blocks_world_budget.py --steps 3000 5000 7500 10000 15000 --seeds 0 1 2 3 4 \
	    --out $(or $(OUT),results/blocks-world-budget)/blocks_world_budget

clean:
	rm -rf outputs multirun .cache .pytest_cache
