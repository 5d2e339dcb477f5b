# Two entry points for a fresh machine (only Python >= 3.11 and pip needed):
#   make demo   set up .venv and run the main experiment with its plots (out/)
#   make test   set up .venv and run the test suite (slow tests excluded)
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test test-slow lint bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e ".[test]"
	touch $(STAMP)

demo: $(STAMP)
	MUJOCO_GL=egl $(BIN)/stiffflop experiment tip --backend kinematic --overwrite

test: $(STAMP)
	MUJOCO_GL=egl $(BIN)/python -m pytest

test-slow: $(STAMP)
	MUJOCO_GL=egl $(BIN)/python -m pytest -m slow

lint: $(STAMP)
	$(BIN)/ruff check stiffflop_mj tests experiments

clean:
	rm -rf $(VENV) out
