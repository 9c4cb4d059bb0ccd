# Two commands on a fresh machine (Python 3.11, nothing installed by hand):
#   make run    sets up .venv and runs the main job on a small default
#   make test   sets up .venv and runs the test suite (the full suite, as CI does; prints its slowest tests)
#   make test-fast   the suite without the tests marked slow (the CI study): for development
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: run test test-fast bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e ".[test,ray,deploy]"
	touch $(STAMP)

run: $(STAMP)
	$(VENV)/bin/seqampc demo --out demo

test: $(STAMP)
	$(PY) -m pytest -q --durations=15

test-fast: $(STAMP)
	$(PY) -m pytest -q -m "not slow"

bench: $(STAMP)
	$(PY) benchmarks/expert_speed.py

clean:
	rm -rf $(VENV) .pytest_cache
