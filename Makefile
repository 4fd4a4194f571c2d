# Set-up and everyday commands. Each target creates the virtual environment on first use.
#   make compare - the main job: geoaac-gym compare (bundled MT10 policy, fixed/MS/SA/GeoAAC, report)
#   make demo   - every horizon selector on a chunked Reacher-v5 env with an analytic flow
#   make test   - the fast test suite (what CI runs);  make test-all  - slow tests too
#   make lint   - ruff and mypy;  make bench  - the benchmarks of benchmarks/README.md (~8 min)
#   make install-lerobot / test-lerobot - the second environment: Python 3.12, lerobot 0.6.1,
#                 torch 2.11 (PyPI's CUDA build, ~6 GB; runs on the CPU), and its LeRobot tests
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

# LeRobot 0.6.1 needs Python >= 3.12: the first python3.12 that runs (pyenv's shim may not).
LEROBOT_PYTHON ?= $(shell for p in python3.12 $$HOME/.pyenv/versions/3.12*/bin/python3.12; do \
	$$p -c pass 2>/dev/null && { echo $$p; break; }; done)
LEROBOT_VENV ?= .venv-lerobot
LEROBOT_STAMP := $(LEROBOT_VENV)/.installed
# The tests that need the real LeRobot packages (they skip in the default environment).
LEROBOT_TESTS := tests/test_lerobot_adapter.py tests/test_lerobot_smolvla.py \
	tests/test_lerobot_attention.py tests/test_lerobot_eval.py tests/test_adapter_recipes.py \
	tests/test_lerobot_temporal_ensemble.py

export MUJOCO_GL ?= egl

.PHONY: install install-lerobot compare demo test test-all test-lerobot lint bench clean

$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	# torch first, pinned: a bare torch requirement would resolve to a multi-GB CUDA build.
	$(BIN)/python -m pip install -q torch==2.13.0
	$(BIN)/python -m pip install -q -c constraints.txt -e ".[test,ray,video]"
	touch $(STAMP)

install: $(STAMP)

$(LEROBOT_STAMP): pyproject.toml constraints-lerobot.txt
	@test -n "$(LEROBOT_PYTHON)" || { echo "install-lerobot: no python3.12 found (set LEROBOT_PYTHON=...)"; exit 1; }
	$(LEROBOT_PYTHON) -m venv $(LEROBOT_VENV)
	$(LEROBOT_VENV)/bin/python -m pip install -q --upgrade pip
	# lerobot 0.6.1 accepts torch < 2.12: PyPI's 2.11 is the CUDA build (it runs on the CPU too).
	$(LEROBOT_VENV)/bin/python -m pip install -q torch==2.11.0 torchvision==0.26.0
	$(LEROBOT_VENV)/bin/python -m pip install -q -c constraints-lerobot.txt -e ".[test,lerobot]"
	touch $(LEROBOT_STAMP)

install-lerobot: $(LEROBOT_STAMP)

compare: $(STAMP)
	$(BIN)/geoaac-gym compare

demo: $(STAMP)
	$(BIN)/python examples/chunked_selectors.py

test: $(STAMP)
	$(BIN)/python -m pytest -q -m "not slow"

test-all: $(STAMP)
	$(BIN)/python -m pytest -q

test-lerobot: $(LEROBOT_STAMP)
	HF_HUB_OFFLINE=1 $(LEROBOT_VENV)/bin/python -m pytest -q -m "not slow" $(LEROBOT_TESTS)

lint: $(STAMP)
	$(BIN)/ruff check . && $(BIN)/ruff format --check . && $(BIN)/mypy

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_core.py
	$(BIN)/python benchmarks/bench_policy.py --threads 1  # as the documented figures
	$(BIN)/python benchmarks/bench_eval.py

clean:
	rm -rf $(VENV) $(LEROBOT_VENV) .pytest_cache .hypothesis .ruff_cache *.egg-info
