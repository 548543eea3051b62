# Two commands do all the set-up on a fresh machine: `make demo` and `make test`.
# Both create (or refresh, when pyproject.toml changed) the local virtual environment first.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test lint bench venv clean

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test,viewer]'
	touch $(STAMP)

venv: $(STAMP)

# The demo's patient moves (issue 15: +-5 mm at 0.3 Hz, drift, flinches; the wall and the load cell on), handed
# to the simulator as overrides: configs/ stays a still patient. `--head-motion off` for the still one.
demo: $(STAMP)
	$(PY) -m services.demo --head-motion on

test: $(STAMP)
	$(VENV)/bin/ruff check services tests bench
	$(VENV)/bin/mypy
	$(PY) -m pytest -q -n 2 tests

# The suite on a busy machine: one CPU hog per core for the whole session (tests/conftest.py cpu_hog).
.PHONY: test-hog
test-hog: $(STAMP)
	SWAB_CPU_HOG=1 $(PY) -m pytest -q -n 2 tests

# The fault-injection matrix (issue 10): `make chaos` runs the quick preset (~10 min); the full matrix
# (every service and the router, killed or frozen, at every step: ~2 h) is `$(PY) bench/chaos.py`.
.PHONY: chaos
chaos: $(STAMP)
	SWAB_INSECURE=1 $(PY) bench/chaos.py --quick

lint: $(STAMP)
	$(VENV)/bin/ruff check services tests bench
	$(VENV)/bin/mypy

# The bus benchmarks and the chaos matrix measure timing and safety in plain TCP (SWAB_INSECURE=1, their own
# loopback routers); bench/tls.py measures what mutual TLS and the access control add.
bench: $(STAMP)
	$(PY) bench/kinematics.py
	$(PY) bench/ik.py
	$(PY) bench/motion.py
	SWAB_INSECURE=1 $(PY) bench/motors.py
	SWAB_INSECURE=1 $(PY) bench/stage.py
	SWAB_INSECURE=1 $(PY) bench/vision.py
	SWAB_INSECURE=1 $(PY) bench/recorder.py
	SWAB_INSECURE=1 $(PY) bench/jitter.py
	SWAB_INSECURE=1 $(PY) bench/stack.py
	SWAB_INSECURE=1 $(PY) bench/procedure.py
	$(PY) bench/tls.py

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache
