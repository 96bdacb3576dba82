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

# Python caches the bytecode it compiles (__pycache__/, ignored by git) even where the environment
# sets PYTHONDONTWRITEBYTECODE: without the cache every process (each test worker, each CLI
# subprocess a test starts) compiles torch, scipy and ours from source again, about 3 s apiece
unexport PYTHONDONTWRITEBYTECODE

# uv installs what torch leaves, in parallel and without compiling bytecode (Python compiles what it
# imports): the set-up takes about a third of pip's time. pip installs torch and uv themselves.
INSTALL := $(VENV)/bin/uv pip install -q --python $(PY)

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	# torch first, pinned: the CPU wheel. An open range here would pull a multi-GB CUDA build.
	$(PY) -m pip install --disable-pip-version-check -q --no-compile torch==2.13.0 uv==0.13.15
	$(INSTALL) -e '.[dev]'
	touch $(STAMP)

# Debian packages: EGL for MuJoCo's headless renderer (`risk-mppi render`, make demo's video) and
# Chromium for the browser test of `risk-mppi view`; apt as root, else through sudo; where apt
# cannot, a warning (the renderer's and the browser's tests then fail or skip, naming what is missing)
APT_PKGS := libegl1 libgl1-mesa-dri chromium chromium-driver
define apt_install
@dpkg -s $(1) >/dev/null 2>&1 || { \
	  SUDO=$$([ "$$(id -u)" = 0 ] || echo sudo); \
	  echo "installing Debian packages: $(1)"; \
	  DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -q $(1) >/dev/null || { \
	    $$SUDO apt-get update -q >/dev/null && \
	    DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -q $(1) >/dev/null; } || \
	  echo "warning: could not install $(1)"; }
endef

# the tests' extras (TEST_EXTRAS) and Debian packages (APT_PKGS)
$(RAY_STAMP): $(STAMP)
	$(INSTALL) -e '.[$(TEST_EXTRAS)]'
	$(call apt_install,$(APT_PKGS))
	touch $(RAY_STAMP)

setup: $(STAMP)

# the demo's video of the risk planner's last lap: the `render` extra and EGL
RENDER_STAMP := $(VENV)/.installed-render
$(RENDER_STAMP): $(STAMP)
	$(INSTALL) -e '.[dev,render]'
	$(call apt_install,libegl1 libgl1-mesa-dri)
	touch $(RENDER_STAMP)

demo: $(RENDER_STAMP)
	$(VENV)/bin/risk-mppi demo
	$(VENV)/bin/risk-mppi render --results results/demo --planner risk --out results/demo/flight.mp4

# the tests in two processes (pytest-xdist; a file's tests stay in one, so module fixtures are
# built once), each with one BLAS/torch thread: on 2 cores about 1.5x faster than one process
PYTEST := OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 $(PY) -m pytest -q -n 2 --dist loadfile --durations=10

test: $(RAY_STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(PYTEST)

# the quick loop while editing: every test not marked slow (the Ray tests are slow too)
test-fast: $(STAMP)
	$(PYTEST) -m "not slow"

bench: $(STAMP)
	$(PY) benchmarks/planner.py

clean:
	rm -rf $(VENV) build *.egg-info
