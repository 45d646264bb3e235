# Two commands do all the set-up on a fresh machine: `make run` and `make test`.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: run test lint bench model reproduce compare clean

$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -c constraints.txt -e '.[test,video,rl,fmi,cluster]'
	touch $(STAMP)

run: $(STAMP)
	$(BIN)/deltasim run --traj T1 --ctrl fopid --out runs --plot

# The README's test command: style and types (configured in pyproject.toml), then the suite.
test: lint
	MUJOCO_GL=egl $(BIN)/python -m pytest

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/mypy

bench: $(STAMP)
	$(BIN)/python scripts/bench.py

model: $(STAMP)
	$(BIN)/python scripts/build_model.py

reproduce: $(STAMP)
	$(BIN)/python scripts/reproduce_paper.py

compare: $(STAMP)
	$(BIN)/python scripts/compare_controllers.py

clean:
	rm -rf $(VENV) runs
