# sir_pyg: every set-up step lives here, so a fresh clone needs only `make test` / `make train`.
SHELL := /bin/bash
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
EXTRAS ?= dev,text,clip,sim,suite
STAMP := $(VENV)/.sir_pyg-installed-$(EXTRAS)
PYTEST_ARGS ?=

.PHONY: venv system test test-all lint typecheck bench bench-suite train clean

# A new venv holds torch's CUDA build for this platform (7.4 GB measured): refuse to start
# one on a disk that cannot take it, instead of failing deep inside pip with ENOSPC.
VENV_MIN_FREE_GB ?= 8

# (Re)install when pyproject.toml changes; the stamp is per extras set.
$(STAMP): pyproject.toml
	@if ! test -x $(PY); then \
		dir=$$(dirname "$(abspath $(VENV))"); \
		free_kb=$$(df -Pk "$$dir" | awk 'NR == 2 {print $$4}'); \
		if [ "$$free_kb" -lt $$(( $(VENV_MIN_FREE_GB) * 1024 * 1024 )) ]; then \
			echo "error: $$(( free_kb / 1024 / 1024 )) GB free under $$dir; the virtual environment $(VENV) needs about $(VENV_MIN_FREE_GB) GB (torch's wheels). Free some space, or set VENV=<a path on a larger disk>." >&2; \
			exit 1; \
		fi; \
		$(PYTHON) -m venv $(VENV); \
	fi
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e ".[$(EXTRAS)]"
	$(PY) -c "import torch, torch_geometric, lightning, sir_pyg; print('torch', torch.__version__, '| pyg', torch_geometric.__version__, '| lightning', lightning.__version__)"
	@rm -f $(VENV)/.sir_pyg-installed-*
	@touch $@

venv: $(STAMP)

# System packages: Debian's chromium renders the HTML report in a test (skipped, with the
# install command, where it cannot be installed: not root or no apt-get).
system:
	@if command -v chromium >/dev/null 2>&1; then :; \
	elif [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then \
		echo "installing chromium (headless browser for the report test)"; \
		(apt-get install -y -qq chromium >/dev/null 2>&1 || \
		 (apt-get update -qq >/dev/null 2>&1 && apt-get install -y -qq chromium >/dev/null 2>&1)) || \
		echo "warning: could not install chromium; the HTML report test will be skipped" >&2; \
	else echo "note: chromium missing (apt-get install -y chromium); its test will be skipped" >&2; fi

# Fast default suite (minutes). Heavier tests are marked `slow`: `make test-all`.
test: $(STAMP) system
	OMP_WAIT_POLICY=PASSIVE $(PY) -m pytest -m "not slow" $(PYTEST_ARGS)

test-all: $(STAMP) system
	OMP_WAIT_POLICY=PASSIVE $(PY) -m pytest $(PYTEST_ARGS)

lint: $(STAMP)
	$(PY) -m ruff check sir_pyg tests benchmarks examples
	$(PY) -m ruff format --check sir_pyg tests benchmarks examples

typecheck: $(STAMP)
	$(PY) -m mypy

# SparseGATv2 vs PyG GATv2Conv (forward+backward); writes benchmarks/results/*.json.
bench: $(STAMP)
	$(PY) benchmarks/bench_sparse_gatv2.py $(BENCH_ARGS)

# The benchmarks suite (benchmarks/suite): the paper's experiments, cell by cell; re-run
# to resume (a finished cell is never recomputed). `python -m benchmarks.suite status`.
SUITE_PROFILE ?= quick
bench-suite: $(STAMP)
	OMP_WAIT_POLICY=PASSIVE $(PY) -m benchmarks.suite run --profile $(SUITE_PROFILE) $(SUITE_ARGS)

# The main job: collects the demos (scripted experts), pre-trains the crop encoder, builds
# the scene-graph cache, trains SIR and prints the final rollout success (trained vs
# untrained). OMP_WAIT_POLICY=PASSIVE: with rendering/rollout workers beside the trainer,
# OpenMP's spinning threads slow torch 10-80x on 2 cores (measured). Resumable: re-run after a kill (training resumes from runs/sir/checkpoints/last.ckpt).
train: $(STAMP)
	OMP_WAIT_POLICY=PASSIVE $(VENV)/bin/lightning fit -c conf/sir.yaml --ckpt_path last $(TRAIN_ARGS)

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache .mypy_cache
