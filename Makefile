# Set-up and entry points. `make test` and `make demo` work on a fresh machine:
# they create .venv when missing and install the package with what it needs.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-stamp

.PHONY: test test-slow bench demo clean-venv

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[test]'
	touch $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q -m "not slow"

# The embedded default job (a sitting teddy bear -> "a giraffe", "a horse", "a pig" with the tiny priors) into
# runs/demo; --overwrite replaces only a folder this tool wrote, so a second `make demo` starts afresh.
demo: $(STAMP)
	$(PY) -m posealign_jax.run --out runs/demo --overwrite

test-slow: $(STAMP)
	$(PY) -m pytest -q -m slow

bench: $(STAMP)
	$(PY) benchmarks/bench_poisson.py

clean-venv:
	rm -rf $(VENV)
