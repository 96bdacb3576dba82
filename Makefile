# The two commands of the README:
#   make demo   -- set up a fresh machine and run the main job
#   make test   -- set up a fresh machine and run the test suite
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
RAY_STAMP := $(VENV)/.installed-ray
# what the tests exercise: a real local Ray instance, flight-log formats, rendering, the browser view
TEST_EXTRAS := dev,ray,logs,render,view

.PHONY: demo test test-fast setup bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	# torch first, pinned: the CPU wheel. An open range here would pull a multi-GB CUDA build.
	$(PY) -m pip install --disable-pip-version-check -q torch==2.13.0
	$(PY) -m pip install --disable-pip-version-check -q -e '.[dev]'
	touch $(STAMP)

# the tests' extras (TEST_EXTRAS), and headless Chromium for the browser test of `risk-mppi view`
# (Debian's chromium + chromium-driver; apt as root, else through sudo)
$(RAY_STAMP): $(STAMP)
	$(PY) -m pip install --disable-pip-version-check -q -e '.[$(TEST_EXTRAS)]'
	@command -v chromium >/dev/null 2>&1 || { \
	  SUDO=$$([ "$$(id -u)" = 0 ] || echo sudo); \
	  echo "installing Debian's chromium for the browser test"; \
	  DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -q chromium chromium-driver >/dev/null || { \
	    $$SUDO apt-get update -q >/dev/null && \
	    DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -q chromium chromium-driver >/dev/null; } || \
	  echo "warning: could not install chromium: tests/test_view.py's browser test will be skipped"; }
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
