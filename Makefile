# Two commands do all the set-up on a fresh machine: `make run` and `make test`.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
EXTRAS := test,video,rl,fmi,cluster,live,ros2

.PHONY: run test lint bench model reproduce compare clean constraints

$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -c constraints.txt -e '.[$(EXTRAS)]'
	touch $(STAMP)

run: $(STAMP)
	$(BIN)/deltasim run --traj T1 --ctrl fopid --out runs --plot

# The README's test command: style and types (configured in pyproject.toml), then the suite.
test: lint
	MUJOCO_GL=egl $(BIN)/python -m pytest -n 2 --dist loadfile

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

# New constraints: the newest versions pip picks in a fresh venv without constraints.txt; the
# suite (lint and tests) must pass with them before constraints.txt is replaced (atomically).
CONSTRAINTS_VENV := .venv-constraints
constraints:
	rm -rf $(CONSTRAINTS_VENV)
	$(PYTHON) -m venv $(CONSTRAINTS_VENV)
	$(CONSTRAINTS_VENV)/bin/pip install --quiet --upgrade pip
	$(CONSTRAINTS_VENV)/bin/pip install --quiet -e '.[$(EXTRAS)]'
	$(CONSTRAINTS_VENV)/bin/ruff check .
	$(CONSTRAINTS_VENV)/bin/mypy
	MUJOCO_GL=egl $(CONSTRAINTS_VENV)/bin/python -m pytest -n 2 --dist loadfile
	{ grep '^#' constraints.txt; $(CONSTRAINTS_VENV)/bin/pip freeze --all --exclude-editable --exclude pip | sort -f -t= -k1,1; } > .constraints.txt.tmp
	mv .constraints.txt.tmp constraints.txt
	rm -rf $(CONSTRAINTS_VENV)
	@echo "constraints.txt updated; commit it with the mujoco version it names (docs/installing.md)"

clean:
	rm -rf $(VENV) $(CONSTRAINTS_VENV) runs
