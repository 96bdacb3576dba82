# The two commands of the README:
#   make demo   -- set up a fresh machine and run the main job
#   make test   -- set up a fresh machine and run the test suite
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
RAY_STAMP := $(VENV)/.installed-ray

.PHONY: demo test test-fast setup bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	# torch first, pinned: the CPU wheel. An open range here would pull a multi-GB CUDA build.
	$(PY) -m pip install --disable-pip-version-check -q torch==2.13.0
	$(PY) -m pip install --disable-pip-version-check -q -e '.[dev]'
	touch $(STAMP)

# the tests also exercise a real local Ray instance: the `ray` extra
$(RAY_STAMP): $(STAMP)
	$(PY) -m pip install --disable-pip-version-check -q -e '.[dev,ray]'
	touch $(RAY_STAMP)

setup: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/risk-mppi demo

test: $(RAY_STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(PY) -m pytest -q

# the quick loop while editing: every test not marked slow (the Ray tests are slow too)
test-fast: $(STAMP)
	$(PY) -m pytest -q -m "not slow"

bench: $(STAMP)
	$(PY) benchmarks/planner.py

clean:
	rm -rf $(VENV) build *.egg-info
