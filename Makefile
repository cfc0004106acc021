# Two entry points (README.md): `make demo` runs the app on simulated nodes,
# `make test` runs the whole suite. Both create .venv/ here and install into it.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP_APP := $(VENV)/.installed-app
STAMP_TEST := $(VENV)/.installed-test
# setuptools announces every editable install that maps folders (server/ -> ahrs_mocap.server)
# with an "Editable installation" notice; it is information, not a packaging problem.
EDITABLE_QUIET := PYTHONWARNINGS="ignore:Editable installation"

.PHONY: demo test test-busy lint chromium blender clean bench

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

$(STAMP_APP): pyproject.toml | $(BIN)/python
	$(EDITABLE_QUIET) $(BIN)/python -m pip install --quiet -e .
	touch $@

$(STAMP_TEST): pyproject.toml | $(BIN)/python
	$(EDITABLE_QUIET) $(BIN)/python -m pip install --quiet -e '.[test]'
	touch $@ $(STAMP_APP)

# Flags for `mocap serve`, for example `make demo ARGS="--port 8123"`.
ARGS ?=

demo: $(STAMP_APP)
	$(BIN)/mocap serve $(ARGS)

# Debian's chromium for the browser tests; installed only when missing and we are root.
chromium:
	@if [ ! -x /usr/bin/chromium ]; then \
	  if [ "$$(id -u)" = "0" ] && command -v apt-get >/dev/null; then \
	    echo "installing Debian's chromium for the browser tests"; \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends chromium fonts-liberation >/dev/null; \
	  else \
	    echo "chromium missing and not root: browser tests will be skipped"; \
	  fi; \
	fi

# Debian's blender for the BVH export tests (tests/test_export_bvh.py; they skip without
# it): installed only when missing and we are root. Chosen over the bpy wheel from PyPI:
# one machine-wide install (1 min 38 s here, 154 MB) instead of 374 MB downloaded and
# 836 MB unpacked into every .venv, and a headless start in about 1 s.
blender:
	@if [ ! -x /usr/bin/blender ]; then \
	  if [ "$$(id -u)" = "0" ] && command -v apt-get >/dev/null; then \
	    echo "installing Debian's blender for the BVH export tests"; \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends blender >/dev/null; \
	  else \
	    echo "blender missing and not root: the BVH export tests will be skipped"; \
	  fi; \
	fi

# The suite runs with PYTHONSAFEPATH=1: the repository root is not on sys.path, so only the
# installed name (ahrs_mocap.server, ahrs_mocap.fusion) imports; ruff bans the bare names.
lint: $(STAMP_TEST)
	$(BIN)/ruff check fusion server tests scripts
	$(BIN)/lint-imports

# Two pytest-xdist workers, one test file each at a time (module fixtures built once), the
# files with browser tests handed out first (tests/conftest.py). Most of the suite waits on
# simulations running in real time, so two workers halve it on a 2-core machine.
# The filters' numba kernels are compiled once first (into numba's on-disk cache, two
# processes at once: scripts/compile_kernels.py), so the two workers load them instead of
# each compiling them again.
TEST_WORKERS ?= 2
test: lint chromium blender
	PYTHONSAFEPATH=1 $(BIN)/python scripts/compile_kernels.py
	PYTHONSAFEPATH=1 $(BIN)/python -m pytest -q -n $(TEST_WORKERS) --dist loadfile

# Three fresh clones of HEAD, `make test` in each, one core kept busy by another process
# throughout (RUNS=N, BUSY=0 for quiet runs); prints each summary line and time.
test-busy:
	scripts/test-busy.sh

bench: $(STAMP_TEST)
	$(EDITABLE_QUIET) $(BIN)/python -m pip install --quiet -e '.[test,bench]'
	$(BIN)/mocap bench accuracy

clean:
	rm -rf $(VENV) build *.egg-info
	find fusion -name "*.nbi" -delete -o -name "*.nbc" -delete
