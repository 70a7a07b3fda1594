# sungate — one Makefile for a fresh machine: `make demo`, `make test`.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-test

.PHONY: venv demo test check soak bench lint clean

$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --disable-pip-version-check -e '.[test]'
	@touch $@

venv: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/sungate demo

test: $(STAMP)
	$(PY) -m pytest -q -m "not soak"

# The fast loop: unit tests only (no integration, no long computations, no soak).
check: $(STAMP)
	$(PY) -m pytest -q -m "not soak and not integration and not slow"

soak: $(STAMP)
	$(PY) -m pytest -q -m soak

bench: $(STAMP)
	$(VENV)/bin/sungate bench

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/lint-imports
	$(VENV)/bin/mypy

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .ruff_cache
