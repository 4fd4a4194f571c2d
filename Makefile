# Set-up and everyday commands. Each target creates the virtual environment on first use.
#   make compare - the main job: geoaac-gym compare (bundled MT10 policy, fixed/MS/SA/GeoAAC, report)
#   make demo   - every horizon selector on a chunked Reacher-v5 env with an analytic flow
#   make test   - the fast test suite (what CI runs);  make test-all  - slow tests too
#   make lint   - ruff;  make bench  - the benchmarks of benchmarks/README.md (~8 min)
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

export MUJOCO_GL ?= egl

.PHONY: install compare demo test test-all lint bench clean

$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	# torch first, pinned: a bare torch requirement would resolve to a multi-GB CUDA build.
	$(BIN)/python -m pip install -q torch==2.13.0
	$(BIN)/python -m pip install -q -c constraints.txt -e ".[test,ray,video]"
	touch $(STAMP)

install: $(STAMP)

compare: $(STAMP)
	$(BIN)/geoaac-gym compare

demo: $(STAMP)
	$(BIN)/python examples/chunked_selectors.py

test: $(STAMP)
	$(BIN)/python -m pytest -q -m "not slow"

test-all: $(STAMP)
	$(BIN)/python -m pytest -q

lint: $(STAMP)
	$(BIN)/ruff check . && $(BIN)/ruff format --check .

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_core.py
	$(BIN)/python benchmarks/bench_policy.py --threads 1  # as the documented figures
	$(BIN)/python benchmarks/bench_eval.py

clean:
	rm -rf $(VENV) .pytest_cache .hypothesis .ruff_cache *.egg-info
