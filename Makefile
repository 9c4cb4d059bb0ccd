# Two commands on a fresh machine (Python 3.11, nothing installed by hand):
#   make run    sets up .venv and runs the main job on a small default
#   make test   sets up .venv and runs the test suite (the full suite, as CI does; prints its slowest tests)
#   make test-fast   the suite without the tests marked slow (the CI study): for development
#   make test-latest the suite in .venv-latest against the newest versions the registry serves (no constraints)
#   make docs   builds the documentation site into site/ (warnings are errors; the suite builds it too)
# Both install the package versions the suite last passed with (constraints.txt); CONSTRAINTS= (empty) installs
# the newest versions into .venv instead.
PYTHON ?= python3
VENV   ?= .venv
CONSTRAINTS ?= constraints.txt
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
PIN    := $(if $(CONSTRAINTS),-c $(CONSTRAINTS),)

.PHONY: run test test-fast test-latest docs bench clean

$(STAMP): pyproject.toml $(CONSTRAINTS)
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet $(PIN) torch==2.13.0
	$(PY) -m pip install --quiet $(PIN) -e ".[test,ray,deploy,docs]"
	touch $(STAMP)

run: $(STAMP)
	$(VENV)/bin/seqampc demo --out demo

test: $(STAMP)
	$(PY) -m pytest -q --durations=15

test-fast: $(STAMP)
	$(PY) -m pytest -q -m "not slow"

test-latest:
	$(MAKE) test VENV=.venv-latest CONSTRAINTS=

docs: $(STAMP)
	NO_MKDOCS_2_WARNING=1 $(PY) -m mkdocs build --strict

bench: $(STAMP)
	$(PY) benchmarks/expert_speed.py

clean:
	rm -rf $(VENV) .venv-latest .pytest_cache site
