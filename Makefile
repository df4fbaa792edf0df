# Two commands for a new user: `make demo` and `make test`.
# Each creates .venv (Python >= 3.11) and installs the pinned dependencies when missing.
PYTHON ?= python3.11
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: demo test bench venv clean

$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV) || python3 -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	@touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/silojax run silojax/scenes/demo-bin.toml -o results/demo/demo.h5 --overwrite
	$(VENV)/bin/silojax plot results/demo/demo.h5 -o results/demo

# The longest tests first (measured), so that the two workers, which take one test (or one
# module's fixture group) at a time, finish together; the rest of tests/ follows in its own order.
SLOW_TESTS := tests/test_experiments_discharge.py tests/test_experiments.py tests/test_experiments_calibrate_fill.py \
              tests/test_janssen.py tests/test_experiments_calibrate.py tests/test_readme.py tests/test_notebooks.py \
              tests/test_discharge.py tests/test_numerics.py tests/test_sweep.py tests/test_inlet.py tests/test_air.py \
              tests/test_calibrate.py tests/test_neighbors.py

test: $(STAMP)
	$(VENV)/bin/ruff check silojax tests experiments
	$(PY) -m pytest -q -n 2 --dist loadgroup --no-loadscope-reorder --durations=12 $(SLOW_TESTS) tests

bench: $(STAMP)
	$(PY) experiments/bench_step.py

clean:
	rm -rf $(VENV) results .pytest_cache
