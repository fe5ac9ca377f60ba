# Two targets do all the set-up on a fresh machine: `make demo` and `make test`.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
PIP := $(PY) -m pip

.PHONY: demo test train study lint format bench clean

# torch is pinned first: this machine's pip serves a local CPU build of 2.13.0; any other request
# for torch would pull a multi-GB CUDA build.
$(VENV)/.torch:
	$(PYTHON) -m venv $(VENV)
	$(PIP) install --quiet --upgrade pip
	$(PIP) install --quiet torch==2.13.0
	touch $@

$(VENV)/.demo: $(VENV)/.torch pyproject.toml
	$(PIP) install --quiet -e ".[train,plot]"
	touch $@

$(VENV)/.test: $(VENV)/.torch pyproject.toml
	$(PIP) install --quiet -e ".[test,plot,torchrl]" torch==2.13.0
	touch $@

demo: $(VENV)/.demo
	$(PY) -m training.demo

test: $(VENV)/.test
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(PY) -m pytest -q

# The shipped runs keep only their data files (the zips and pickles are code, for --resume of
# one's own runs; the wheel ships none, tests/test_packaging.py checks it).
# Regenerates the checked-in models (about 45 min on 2 cores): tuned gains for 0.05 s and 0.01 s,
# then one run per mode.
# The checked-in files are replaced explicitly: --write-configs (tuned gains), --overwrite (runs).
train: $(VENV)/.demo
	$(PY) -m training.gain_search --write-configs
	$(PY) -m training.gain_search --control-dt 0.01 --write-configs
	for mode in single multi residual; do \
		$(PY) -m training.train_ppo --mode $$mode --seed 0 --out training/models/$$mode --overwrite --no-progress-bar || exit 1; \
		rm -rf training/models/$$mode/checkpoints training/models/$$mode/*.zip training/models/$$mode/*.pkl; \
	done

# The whole benchmark (docs/results/study): gain searches on every scenario, every seed of
# every (mode, training preset), the comparison on every scenario, the wall-time table.
study: $(VENV)/.demo
	$(PY) -m training.study --jobs 2 --seeds 5

lint: $(VENV)/.test
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

format: $(VENV)/.test
	$(VENV)/bin/ruff check --fix .
	$(VENV)/bin/ruff format .

# Benchmarks against VMAS and MPE2 run in a separate environment: mpe2 pulls pygame-ce,
# which replaces pygame's module (see pyproject.toml, extra `bench`).
BENCH_VENV := .venv-bench
$(BENCH_VENV)/.ok: pyproject.toml
	$(PYTHON) -m venv $(BENCH_VENV)
	$(BENCH_VENV)/bin/python -m pip install --quiet --upgrade pip
	$(BENCH_VENV)/bin/python -m pip install --quiet torch==2.13.0
	$(BENCH_VENV)/bin/python -m pip install --quiet -e ".[bench,torchrl]" "scipy>=1.11" torch==2.13.0
	touch $@

bench: $(BENCH_VENV)/.ok
	$(BENCH_VENV)/bin/python -m benchmarks.single_env
	$(BENCH_VENV)/bin/python -m benchmarks.qp_solvers
	$(BENCH_VENV)/bin/python -m benchmarks.throughput
	$(BENCH_VENV)/bin/python -m benchmarks.startup
	$(BENCH_VENV)/bin/python -m benchmarks.torchrl_env

clean:
	rm -rf $(VENV) $(BENCH_VENV) build dist *.egg-info
