# sir_pyg: every set-up step lives here, so a fresh clone needs only `make test` / `make train`.
SHELL := /bin/bash
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
EXTRAS ?= dev,text,clip,sim
STAMP := $(VENV)/.sir_pyg-installed-$(EXTRAS)
PYTEST_ARGS ?=

.PHONY: venv test test-all lint typecheck bench train clean

# (Re)install when pyproject.toml changes; the stamp is per extras set.
$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e ".[$(EXTRAS)]"
	$(PY) -c "import torch, torch_geometric, lightning, sir_pyg; print('torch', torch.__version__, '| pyg', torch_geometric.__version__, '| lightning', lightning.__version__)"
	@rm -f $(VENV)/.sir_pyg-installed-*
	@touch $@

venv: $(STAMP)

# Fast default suite (minutes). Heavier tests are marked `slow`: `make test-all`.
test: $(STAMP)
	$(PY) -m pytest -m "not slow" $(PYTEST_ARGS)

test-all: $(STAMP)
	$(PY) -m pytest $(PYTEST_ARGS)

lint: $(STAMP)
	$(PY) -m ruff check sir_pyg tests benchmarks examples
	$(PY) -m ruff format --check sir_pyg tests benchmarks examples

typecheck: $(STAMP)
	$(PY) -m mypy

# SparseGATv2 vs PyG GATv2Conv (forward+backward); writes benchmarks/results/*.json.
bench: $(STAMP)
	$(PY) benchmarks/bench_sparse_gatv2.py $(BENCH_ARGS)

# The main job (`lightning fit -c conf/sir.yaml`) arrives with the policies issue.
train: $(STAMP)
	@echo "make train: the SIR training job is not implemented yet (it arrives with the" >&2
	@echo "policies/training issue). What works today: make test, make bench." >&2
	@exit 2

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache .mypy_cache
