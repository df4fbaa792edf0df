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

test: $(STAMP)
	$(VENV)/bin/ruff check silojax tests experiments
	$(PY) -m pytest -q -n 2 --dist loadscope --durations=12 tests

bench: $(STAMP)
	$(PY) experiments/bench_step.py

clean:
	rm -rf $(VENV) results .pytest_cache
