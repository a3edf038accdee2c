# wamlab — every set-up step lives here. Two commands do everything on a fresh machine:
#   make figures   create .venv if missing, then regenerate every figure
#   make test      create .venv if missing, then run pytest
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
PIP := $(PY) -m pip
STAMP := $(VENV)/.wamlab-installed
TORCH_PIN := torch==2.13.0
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl

.PHONY: venv figures figures-quick test test-fast lab lint format bench samples kill-check clean-venv help

help:
	@echo "make figures   - set up .venv if missing, regenerate every figure (executes notebooks/)"
	@echo "make test      - set up .venv if missing, run pytest"
	@echo "make lab       - JupyterLab on the project's kernel"
	@echo "make lint      - ruff check"
	@echo "make bench     - run the benchmarks (JSON under figures/bench/)"
	@echo "make samples   - regenerate the small shipped datasets in data_samples/"
	@echo "make kill-check - kill -9 collect/train/sweep/figures at random points, resume, compare;"
	@echo "                  concurrent runs on one folder, viewers stopped by SIGTERM/SIGHUP/kill -9"

venv: $(STAMP)

# torch is installed first and pinned: the pin takes the CPU wheel on local disk
# (see environment.md); the package's own torch range is then already satisfied.
$(STAMP): pyproject.toml
	bash scripts/ensure_system_deps.sh
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PIP) install --quiet --upgrade pip
	$(PIP) install --quiet "$(TORCH_PIN)"
	$(PIP) install --quiet -e ".[dev]" "$(TORCH_PIN)"
	$(PY) -m ipykernel install --sys-prefix --name wamlab --display-name "wamlab (.venv)" >/dev/null
	@touch $(STAMP)

figures: $(STAMP)
	$(VENV)/bin/wamlab figures $(FIGURES_ARGS)

figures-quick: $(STAMP)
	$(VENV)/bin/wamlab figures --quick $(FIGURES_ARGS)

# pytest exits 5 when it collects no tests: that is a failure here, never a silent pass.
test: $(STAMP)
	@$(PY) -m pytest $(PYTEST_ARGS); rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "make test: pytest collected no tests" >&2; fi; exit $$rc

test-fast: $(STAMP)
	$(PY) -m pytest -m "not slow" $(PYTEST_ARGS)

lab: $(STAMP)
	$(VENV)/bin/jupyter lab --ip=127.0.0.1 --notebook-dir=notebooks $(LAB_ARGS) \
		$$( [ "$$(id -u)" = 0 ] && echo --allow-root )

lint: $(STAMP)
	$(VENV)/bin/ruff check wamlab tests

format: $(STAMP)
	$(VENV)/bin/ruff format wamlab tests

bench: $(STAMP)
	$(VENV)/bin/wamlab bench all

# the shipped sample datasets (deterministic: an unchanged library reproduces the bytes)
samples: $(STAMP)
	$(PY) scripts/make_samples.py $(SAMPLES_ARGS)

# kill -9 at random points during collect, train, a cached sweep and figures; rerun; compare;
# then two runs at once on one output folder (collect, train) and viewers stopped by SIGTERM,
# SIGHUP and kill -9 (scripts/reliability_check.py; KILL_ARGS="--small --kills 1" is quicker)
kill-check: $(STAMP)
	$(PY) scripts/reliability_check.py $(KILL_ARGS)

clean-venv:
	rm -rf $(VENV)
