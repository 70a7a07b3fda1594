# sungate — one Makefile for a fresh machine: `make demo`, `make test`.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-test

CHROMIUM ?= /usr/bin/chromium

.PHONY: venv demo test check soak bench lint clean browser

$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --disable-pip-version-check -e '.[test]'
	@touch $@

venv: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/sungate demo

# Two workers (pytest-xdist): most tests wait on real processes and sockets, and CI has
# two cores; the suite takes ~6 minutes instead of ~9.
test: $(STAMP) browser
	$(PY) -m pytest -q -n 2 -m "not soak"

# The dashboard's browser tests drive Debian's Chromium; install it where we may (root,
# apt), else the tests say why they are skipped.
browser:
	@test -x $(CHROMIUM) || { [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null && \
	  { DEBIAN_FRONTEND=noninteractive apt-get install -y -q chromium >/dev/null 2>&1 || \
	    { apt-get update -q >/dev/null 2>&1 && \
	      DEBIAN_FRONTEND=noninteractive apt-get install -y -q chromium >/dev/null 2>&1; }; }; } || \
	  echo "make: $(CHROMIUM) is missing and could not be installed: browser tests will skip"

# The fast loop: unit tests only (no integration, no long computations, no soak).
check: $(STAMP)
	$(PY) -m pytest -q -n 2 -m "not soak and not integration and not slow"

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
