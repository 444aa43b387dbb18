# fluo-mocap: make run (the main job) and make test, each from a fresh machine with Python 3.11 + pip.
# VENV=path overrides the virtual environment location.

VENV ?= .venv
PYTHON ?= python3.11
PY := $(VENV)/bin/python
PIP := $(PY) -m pip
PACKAGES := fluo_common fluo_mocap_bringup fluo_calib fluo_init fluo_register fluo_segment
SETUP_FILES := $(foreach p,$(PACKAGES),src/$(p)/setup.py)
STAMP := $(VENV)/.fluo-installed
PYTEST_ARGS ?=
RUN_DIR ?= runs/latest

.PHONY: help venv run test test-all bench segment-long lint lock clean

help:
	@echo "make run       set up, generate a phantom session if needed, run the graph, record MCAP, write a report"
	@echo "make test      set up and run the default test suite (1005 tests, about 12-20 min on 2 cores after the install)"
	@echo "make test-all  also the slow scenarios (marker: slow)"
	@echo "make bench     benchmarks, JSON results under runs/bench/"
	@echo "make segment-long  the longer nnU-Net run of docs/segmentation.md (about 80 min on 2 cores: 3815 s + 1075 s in docs/segmentation.md)"
	@echo "make lint      ruff"
	@echo "VENV=$(VENV)  PYTHON=$(PYTHON)"

venv: $(STAMP)

# The install is redone only when a pin, a requirement or a package's setup.py changed.
$(STAMP): constraints.txt requirements.txt requirements-test.txt $(SETUP_FILES)
	@command -v $(PYTHON) >/dev/null || { echo "error: $(PYTHON) not found (set PYTHON=...)"; exit 1; }
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PIP) install --quiet --upgrade "pip>=23.2"
	# torch first and pinned: an unpinned resolve elsewhere would pull another build (README, Set-up).
	$(PIP) install --quiet -c constraints.txt torch==2.14.1 torchvision==0.29.1
	$(PIP) install --quiet -c constraints.txt -r requirements.txt -r requirements-test.txt
	$(PIP) install --quiet --no-deps --no-build-isolation $(foreach p,$(PACKAGES),-e src/$(p))
	touch $(STAMP)

run: $(STAMP)
	$(VENV)/bin/fluo demo --out $(RUN_DIR)

test: $(STAMP)
	$(PY) -m pytest -m "not slow and not bench" $(PYTEST_ARGS)

test-all: $(STAMP)
	$(PY) -m pytest -m "not bench" $(PYTEST_ARGS)

bench: $(STAMP)
	$(PY) -m pytest -m bench tests/bench $(PYTEST_ARGS)

segment-long: $(STAMP)
	PYTHON=$(PY) FLUO=$(VENV)/bin/fluo tests/bench/segment_long_run.sh runs/segment/long

lint: $(STAMP)
	$(PY) -m ruff check src tests

# Re-pin after changing requirements*.txt: freeze what the venv holds.
lock: $(STAMP)
	{ echo "# Exact pins for every package of the environment (pip freeze of a working .venv)."; \
	  echo "# Regenerate with: make lock"; $(PIP) freeze --exclude-editable | grep -v '^-e'; } > constraints.txt

clean:
	rm -rf $(VENV) runs .pytest_cache
