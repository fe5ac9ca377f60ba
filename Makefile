# Two targets do all the set-up on a fresh machine: `make demo` and `make test`.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
PIP := $(PY) -m pip

.PHONY: demo test docs docs-assets train study lint format bench clean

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
	$(PIP) install --quiet -e ".[test,plot,torchrl,benchmarl,rllib,docs]" torch==2.13.0
	touch $@

demo: $(VENV)/.demo
	$(PY) -m training.demo

test: $(VENV)/.test
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(PY) -m pytest -q

# The whole benchmark (docs/results/study) and the shipped runs (training/models/<preset>/<mode>/
# seed<k>, data files only: the zips and pickles are code, for --resume of one's own runs; the
# wheel ships none, tests/test_packaging.py checks it): gain searches on every scenario, every
# seed of every (mode, training preset), the comparison on every scenario, the wall-time table;
# then the 0.01 s gains and table (the same policies at a finer control period).
# The checked-in files are replaced only by the study itself: gains written with --write-configs,
# runs trained in staging folders and moved into place when complete (docs/guide/benchmark.md).
study: $(VENV)/.demo
	$(PY) -m training.study --jobs 2 --seeds 5
	$(PY) -m training.gain_search --control-dt 0.01 --write-configs
	$(PY) -m training.compare --control-dt 0.01 --no-plots --out docs/results/dt0.01

# The documentation site into site/ (open site/index.html; it works offline). Strict: a broken
# link, a missing page or a docstring that fails to render fails it. tests/test_docs.py runs the
# same build, so `make test` does too.
docs: $(VENV)/.test
	NO_MKDOCS_2_WARNING=1 $(PY) -m mkdocs build --strict --site-dir site

# The site's animated rollouts (docs/assets/rollout_*.gif, checked in; the build never renders).
docs-assets: $(VENV)/.test
	$(PIP) install --quiet -e ".[render]" torch==2.13.0
	SDL_VIDEODRIVER=dummy $(PY) docs/_gen/render_assets.py

train: study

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
	$(BENCH_VENV)/bin/python -m pip install --quiet -e ".[bench,torchrl,benchmarl,rllib,train]" "scipy>=1.11" torch==2.13.0
	touch $@

bench: $(BENCH_VENV)/.ok
	$(BENCH_VENV)/bin/python -m benchmarks.single_env
	$(BENCH_VENV)/bin/python -m benchmarks.qp_solvers
	$(BENCH_VENV)/bin/python -m benchmarks.throughput
	$(BENCH_VENV)/bin/python -m benchmarks.startup
	$(BENCH_VENV)/bin/python -m benchmarks.torchrl_env
	$(BENCH_VENV)/bin/python -m benchmarks.scenarios
	$(BENCH_VENV)/bin/python -m benchmarks.rllib_training
	$(BENCH_VENV)/bin/python -m benchmarks.benchmarl_mappo
	$(BENCH_VENV)/bin/python -m benchmarks.study_backends

clean:
	rm -rf $(VENV) $(BENCH_VENV) build dist site *.egg-info
