# The README's two commands: `make test` and `make demo`. Each builds .venv on first use.
PY      ?= python3
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed
# torch from this machine's disk (CPU build); an unpinned torch would pull a multi-GB CUDA build.
TORCH   := torch==2.13.0
DATA    ?= data

.PHONY: test test-fast demo lint bench clean venv

# uv fetches and unpacks the wheels in parallel (pip does one at a time). It does not read
# pip's configuration, so the find-links pip is set up with (where a machine keeps its CPU torch)
# are handed to it.
UV          = $(BIN)/uv pip install -q --python $(BIN)/python
FIND_LINKS  = $(shell $(PY) -m pip config list 2>/dev/null | sed -n "s/.*find-links='\(.*\)'$$/\1/p" \
                | tr ' ' '\n' | sort -u | sed 's/^/--find-links /')

# The install compiles no bytecode up front (some 14,000 files, most never imported): each module
# is compiled by its first import and cached in .venv, so Python must be allowed to write it.
unexport PYTHONDONTWRITEBYTECODE

venv: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q 'uv>=0.5'
	$(UV) $(FIND_LINKS) $(TORCH)
	$(UV) $(FIND_LINKS) -e '.[dev]'
	touch $(STAMP)

# Two test processes (pytest-xdist), the cores of a CI machine: most tests run on one core.
test: $(STAMP)
	$(BIN)/python -m pytest -n 2

# The fast tier: no simulated capture, no training, no Monte Carlo (meant to take under a
# minute; docs/benchmarks.md has what it takes), its tests spread over the cores
# (pytest-xdist): most of them start a CLI process.
test-fast: $(STAMP)
	$(BIN)/python -m pytest -m "not integration" -n auto

lint: $(STAMP)
	$(BIN)/ruff check labkit calib chinet eval tests

demo: $(STAMP)
	$(BIN)/python -m labkit.apps.demo --data-root $(DATA)

bench: $(STAMP)
	$(BIN)/python -m eval.bench all

clean:
	rm -rf $(VENV) build *.egg-info
