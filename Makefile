# Two entry points for a fresh machine (only Python >= 3.11 and pip needed):
#   make demo   set up .venv and run the main experiment with its plots (out/)
#   make test   set up .venv and run the test suite on both cores (slow tests excluded)
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test test-slow lint wheel clean

# One pip install: the package (editable, so it reads models/ and experiments/tasks/ in place) and its test extra.
$(STAMP): pyproject.toml setup.py
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --disable-pip-version-check -e ".[test]"
	touch $(STAMP)

demo: $(STAMP)
	MUJOCO_GL=egl $(BIN)/stiffflop experiment tip --overwrite

test: $(STAMP)
	MUJOCO_GL=egl $(BIN)/python -m pytest -n 2 --durations=15

test-slow: $(STAMP)
	MUJOCO_GL=egl $(BIN)/python -m pytest -n 2 -m slow

lint: $(STAMP)
	$(BIN)/ruff check stiffflop_mj tests experiments setup.py

wheel: $(STAMP)
	rm -rf build
	$(BIN)/pip wheel --quiet --no-deps --no-build-isolation -w dist .

clean:
	rm -rf $(VENV) out build dist
