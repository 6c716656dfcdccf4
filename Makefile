# synloc-exp: `make help` lists the targets.
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
SCALE  ?= demo
PORT   ?= 5000
DB     := $(CURDIR)/mlflow.db
ONLY   ?=
ARGS   ?=
DEVKIT ?= /tmp/venv-devkit
UPSTREAM ?= /tmp/venv-upstream
SAHI   ?= /tmp/venv-sahi

.DEFAULT_GOAL := help
.PHONY: help install test test-slow test-release test-upstream test-extras lint format bench ui demo ablations paper-dryrun devkit-venv upstream-venv sahi-venv clean distclean

help: ## list the targets
	@grep -E '^[a-zA-Z_-]+:.*## ' $(MAKEFILE_LIST) | awk 'BEGIN {FS = ":.*## "}; {printf "  %-12s %s\n", $$1, $$2}'

$(STAMP): pyproject.toml
	python3 -m venv $(VENV)
	$(PY) -m pip install -e '.[dev]'
	touch $(STAMP)

install: $(STAMP) ## create .venv and install the package with its dev extras (-e .[dev])

test: $(STAMP) ## run the default test suite (installs first if needed)
	$(PY) -m pytest

test-slow: $(STAMP) ## run the slow tests (end-to-end CLI runs, longer trainings)
	$(PY) -m pytest -m slow

test-release: $(STAMP) ## every ablation arm at smoke scale on release-shaped data, 4K and full-HD frames (CI runs it)
	$(PY) -m pytest -m release

test-upstream: $(STAMP) ## compare the networks with mmpose's and mmdet's own code (needs make upstream-venv)
	SYNLOC_UPSTREAM_PYTHON=$(UPSTREAM)/bin/python $(PY) -m pytest -m upstream

test-extras: $(STAMP) ## install the optional extras into .venv (.[dev,yolo26,slurm]; YOLO26 is AGPL-3.0) and run their tests
	$(PY) -m pip install -e '.[dev,yolo26,slurm]'
	$(PY) -m pytest -m extras

lint: $(STAMP) ## ruff lint and format check, and the layer contract (import-linter)
	$(VENV)/bin/ruff check src tests benchmarks tools
	$(VENV)/bin/ruff format --check src tests benchmarks tools
	$(VENV)/bin/lint-imports

format: $(STAMP) ## apply ruff's fixes and formatting
	$(VENV)/bin/ruff check --fix src tests benchmarks tools
	$(VENV)/bin/ruff format src tests benchmarks tools

bench: $(STAMP) ## print the benchmark figures (ONLY=name runs one file)
	$(PY) benchmarks/run.py $(ONLY)

.PHONY: gpu-check
gpu-check: $(STAMP) ## RTMDet-m / RTMPose-X training steps/s and BAAT 4K frames/s on the GPU beside the CPU (ARGS=--dryrun, --cpu-only)
	$(PY) tools/gpu_check.py $(ARGS)

ui: $(STAMP) ## open the MLflow UI on the project's tracking database (prints the runs table's address; PORT=...)
	@$(PY) -c "from synloc_exp.orchestration.tracking import ensure_experiment, ui_url; print('runs table:', ui_url('http://127.0.0.1:$(PORT)', ensure_experiment('sqlite:///$(DB)', 'synloc-exp')))"
	$(VENV)/bin/mlflow ui --backend-store-uri sqlite:///$(DB) --host 127.0.0.1 --port $(PORT)

demo: $(STAMP) ## one experiment end to end (A1, demo scale)
	$(PY) -m synloc_exp +experiment=A1 scale=$(SCALE)

ablations: $(STAMP) ## the paper's ablation matrix (SCALE=demo|smoke|paper); tables in outputs/ablations/summary.md
	$(PY) -m synloc_exp +sweeps=ablations scale=$(SCALE) $(ARGS)

# The dry run's own outputs and cache, emptied before each run so that every stage is built and measured.
DRYRUN       ?= $(CURDIR)/outputs/paper_dryrun
DRYRUN_CACHE ?= $(CURDIR)/cache/paper_dryrun

paper-dryrun: $(STAMP) ## the seven-arm ablation at the paper's networks and tiling, 2 4K frames per split, CPU, <= 20 min; prints each stage's RSS, disk, s per step, crop and frame
	rm -rf $(DRYRUN) $(DRYRUN_CACHE)
	start=$$(date +%s); \
	$(PY) -m synloc_exp +sweeps=ablations scale=paper_dryrun paths.outputs_dir=$(DRYRUN) \
		paths.cache_dir=$(DRYRUN_CACHE) hydra.sweep.dir=$(DRYRUN)/sweep $(ARGS) && \
	$(PY) -m synloc_exp.reporting.dryrun $(DRYRUN)/sweep --cache-dir $(DRYRUN_CACHE) \
		--tracking-uri "$${MLFLOW_TRACKING_URI:-sqlite:///$(DB)}" --wall-s $$(( $$(date +%s) - start ))

devkit-venv: $(STAMP) ## a venv with the SynLoc devkit's own scorer (numpy<2), for golden fixtures and bench ratios
	python3 -m venv $(DEVKIT)
	$(DEVKIT)/bin/pip install "numpy<2" xtcocotools==1.14.3 sskit==0.6.0 scipy pillow
	echo "$(CURDIR)/$(VENV)/lib/python3.11/site-packages" > $(DEVKIT)/lib/python3.11/site-packages/zz_main.pth

upstream-venv: $(STAMP) ## a venv with mmpose 1.3.2 and mmdet 3.3.0 (no compiled ops), for make test-upstream
	python3 -m venv $(UPSTREAM)
	$(UPSTREAM)/bin/pip install --no-deps -r tools/upstream/requirements.txt
	echo "$(CURDIR)/$(VENV)/lib/python3.11/site-packages" > $(UPSTREAM)/lib/python3.11/site-packages/zz_main.pth

# The .pth lines reach the project venv's packages and, since the editable install's own .pth is not read from an
# added path, the package's source.
sahi-venv: $(STAMP) ## a venv with SAHI 0.12.8 (opencv-python, shapely), for make bench's SAHI ratio and pytest -m sahi
	python3 -m venv $(SAHI)
	$(SAHI)/bin/pip install --no-deps -r tools/sahi/requirements.txt
	printf '%s\n' "$(CURDIR)/$(VENV)/lib/python3.11/site-packages" "$(CURDIR)/src" > $(SAHI)/lib/python3.11/site-packages/zz_main.pth

clean: ## remove run outputs and tool caches (keeps data, stage cache and the MLflow database)
	rm -rf outputs multirun .pytest_cache .ruff_cache .hypothesis .grimp_cache .import_linter_cache
	find . -name __pycache__ -type d -prune -not -path './$(VENV)/*' -exec rm -rf {} +

distclean: clean ## also remove generated data, the stage cache, the MLflow database and artifacts, and .venv
	rm -rf data cache mlflow.db mlflow.db.lock mlartifacts $(VENV)
