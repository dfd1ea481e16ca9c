# CRAM Teleop: `make run` starts the app, `make test` runs the whole suite.
# Both create .venv and install what they need on a fresh machine.

PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-test
BENCH_STAMP := $(VENV)/.installed-bench
SUDO   := $(shell [ "$$(id -u)" -eq 0 ] || echo sudo)
CHROMIUM := /usr/bin/chromium
export OMP_NUM_THREADS ?= 1
export OPENBLAS_NUM_THREADS ?= 1

.PHONY: run test lint format bench urdf chromium clean

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q -e '.[test]'
	touch $@

# The compiled IK kernels (numba caches them beside the source): compile once, up front,
# rather than in the first process that needs them.
KERNELS := $(VENV)/.kernels-compiled
$(KERNELS): $(STAMP) server/cram_teleop/core/_kernels.py server/cram_teleop/core/_broad_phase.py server/cram_teleop/core/_rows.py server/cram_teleop/core/_tick.py
	@echo "compiling the IK and collision kernels (about 30 s, once)"
	$(PY) -c "import cram_teleop.core._kernels, cram_teleop.core._broad_phase, cram_teleop.core._rows, cram_teleop.core._tick"
	touch $@

$(BENCH_STAMP): $(STAMP)
	$(PY) -m pip install -q -e '.[test,bench]'
	touch $@

# Debian's chromium for the Playwright browser tests (Playwright's own download does not work here).
$(CHROMIUM):
	$(SUDO) apt-get update -q
	DEBIAN_FRONTEND=noninteractive $(SUDO) apt-get install -y -q --no-install-recommends chromium

chromium: $(CHROMIUM)

run: $(STAMP) $(KERNELS)
	$(VENV)/bin/cram-teleop serve --with-drive-sim

test: $(STAMP) $(KERNELS) $(CHROMIUM)
	$(VENV)/bin/ruff check --no-cache server tests bench examples
	$(VENV)/bin/ruff format --no-cache --check server tests bench examples
	$(PY) -m pytest

lint: $(STAMP)
	$(VENV)/bin/ruff check --no-cache server tests bench examples

format: $(STAMP)
	$(VENV)/bin/ruff format server tests bench examples
	$(VENV)/bin/ruff check --fix server tests bench examples

bench: $(BENCH_STAMP) $(KERNELS)
	$(PY) bench/bench_ik.py
	$(PY) bench/bench_measures.py
	$(PY) bench/bench_solve.py

urdf: $(STAMP)
	$(VENV)/bin/cram-teleop gen-urdf

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache .hypothesis
