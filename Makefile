# spintrack: every target creates its own virtual environment in .venv (VENV= and PYTHON= choose another,
# e.g. `make test PYTHON=/root/.pyenv/versions/3.10.13/bin/python VENV=.venv-3.10`).
PYTHON ?= python3
VENV   ?= .venv
# the oldest and the newest supported Python besides the default python3 (issue 17), from pyenv;
# `make test-pythons` runs the suite on each in its own .venv-X.Y (docs/testing.md)
PYENV_ROOT    ?= $(HOME)/.pyenv
EXTRA_PYTHONS ?= 3.10.13 3.13.0
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
DOCS_STAMP := $(VENV)/.installed-docs

.PHONY: install demo test check-pythons test-pythons bench wheel-check docs clean

install: $(STAMP)

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	touch $(STAMP)

demo: install
	mkdir -p build
	$(VENV)/bin/spintrack demo --out build/demo

# the docs' console transcripts (tests/test_docs_transcripts.py, about 2 minutes) run with `make docs`.
# The suite runs on TEST_WORKERS processes (pytest-xdist; a test file stays on one worker, so its
# module-scoped simulations are made once); TEST_WORKERS=0 runs it in this process.
TEST_WORKERS ?= auto
test: install
	$(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadfile -m "not transcripts"

# every one of EXTRA_PYTHONS is installed (pyenv), or a clear message and exit status 1
check-pythons:
	@missing=; for v in $(EXTRA_PYTHONS); do \
	    [ -x $(PYENV_ROOT)/versions/$$v/bin/python ] || missing="$$missing $$v"; \
	done; \
	if [ -n "$$missing" ]; then \
	    echo "check-pythons: Python$$missing not installed under $(PYENV_ROOT)/versions (pyenv install$$missing)" >&2; exit 1; \
	fi

# the suite on each of EXTRA_PYTHONS in its own venv (.venv-3.10, ...); all are run, and it fails if any fails
test-pythons: check-pythons
	@failed=; for v in $(EXTRA_PYTHONS); do \
	    echo "test-pythons: Python $$v in .venv-$${v%.*}"; \
	    $(MAKE) --no-print-directory test PYTHON=$(PYENV_ROOT)/versions/$$v/bin/python VENV=.venv-$${v%.*} \
	        || failed="$$failed $$v"; \
	done; \
	if [ -n "$$failed" ]; then echo "test-pythons: FAILED on Python$$failed" >&2; exit 1; fi

bench: install
	$(PY) -m tests.benchmarks.run_all

# the built wheel, installed in a fresh environment outside the checkout, runs every command
wheel-check: install
	.ci/wheel_check.sh

# the documentation site in build/site: docs/*.md and the API reference from the docstrings
# (mkdocs.yml); --strict turns every warning (broken link or anchor, unresolvable cross-reference,
# docstring griffe cannot parse) into a failure
docs: $(DOCS_STAMP)
	$(VENV)/bin/mkdocs build --strict --site-dir build/site
	$(PY) -m pytest -q -m transcripts tests/test_docs_transcripts.py

$(DOCS_STAMP): $(STAMP)
	$(PY) -m pip install --quiet -e '.[docs]'
	touch $(DOCS_STAMP)

clean:
	rm -rf $(VENV) .venv-3.* build .pytest_cache
