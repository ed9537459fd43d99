# Set-up and entry points. `make test` and `make demo` work on a fresh machine:
# they create .venv when missing and install the package with what it needs.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-stamp

.PHONY: test test-slow bench demo clean-venv

# Two set-ups: `make demo` installs the package and what the job needs (`pip install -e .`); `make test` adds the
# test extra (pytest, hypothesis, and torch/diffusers/transformers for the parity tests) on top.
# lpips (the reference for tests/test_lpips.py) is installed without its dependencies: it requires torchvision,
# whose PyPI wheel does not load against the CPU torch build the test extra pins; the test supplies the trunks.
RUN_STAMP := $(VENV)/.installed-run-stamp

$(RUN_STAMP): pyproject.toml Makefile
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e .
	touch $(RUN_STAMP)

$(STAMP): $(RUN_STAMP)
	$(PY) -m pip install -q -e '.[test]'
	$(PY) -m pip install -q --no-deps 'lpips==0.1.4'
	touch $(STAMP)

# The suite runs in TEST_WORKERS processes (pytest-xdist), a test file per process at a time (`--dist loadfile`),
# so a file's module fixtures and its compiled functions stay shared; 2 matches the 2-core machines it is sized for.
# TEST_WORKERS=0 runs it in this one process.
TEST_WORKERS ?= 2

test: $(STAMP)
	$(PY) -m pytest -q -m "not slow" -n $(TEST_WORKERS) --dist loadfile --durations=30

# The embedded default job (a sitting horse -> "a giraffe", "an elephant", "a dachshund" with the tiny priors) into
# runs/demo; --overwrite replaces only a folder this tool wrote, so a second `make demo` starts afresh.
demo: $(RUN_STAMP)
	$(PY) -m posealign_jax.run --out runs/demo --overwrite

test-slow: $(STAMP)
	$(PY) -m pytest -q -m slow -n $(TEST_WORKERS) --dist loadfile

bench: $(RUN_STAMP)
	$(PY) benchmarks/bench_poisson.py

clean-venv:
	rm -rf $(VENV)
