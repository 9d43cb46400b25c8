# spintrack: every target creates its own virtual environment in .venv.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: install demo test bench wheel-check clean

install: $(STAMP)

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	touch $(STAMP)

demo: install
	$(VENV)/bin/spintrack demo --out build/demo

test: install
	$(PY) -m pytest -q

bench: install
	$(PY) -m tests.benchmarks.run_all

# the built wheel, installed in a fresh environment outside the checkout, runs every command
wheel-check: install
	.ci/wheel_check.sh

clean:
	rm -rf $(VENV) build .pytest_cache
