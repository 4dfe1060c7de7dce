# `make run`, `make test` and `make docs` each create .venv on first use and install the project.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: run test lint docs bench clean

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip

$(STAMP): $(BIN)/python pyproject.toml plugins/robotous_rft/pyproject.toml
	$(BIN)/pip install -q -e ".[dev]"
	$(BIN)/pip install -q -e plugins/robotous_rft
	# compile the numba kernels (the light path's, the line map's, the arm's DLS) into their
	# on-disk cache once, here, so that no test or node process pays the ~20 s JIT
	$(BIN)/python -c "from vfd_hal.jit import warm_up_all; warm_up_all()"
	touch $(STAMP)

run: $(STAMP)
	$(BIN)/vfd run configs/sim.yaml --out runs/latest

test: $(STAMP)
	$(BIN)/python -m pytest

lint: $(STAMP)
	$(BIN)/ruff check .

# The docs site (mkdocs + Material + mkdocstrings) into site/; tests/test_docs.py builds the
# same with --strict. NO_MKDOCS_2_WARNING silences Material's banner about MkDocs 2.0.
docs: $(STAMP)
	NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs build --strict

clean:
	rm -rf $(VENV) runs site
