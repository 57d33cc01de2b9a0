# The two set-up commands of the README. Both bootstrap .venv from the repo's own files.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed-stamp
DEMO_CONFIG ?= configs/paper-case1-eq22.toml
DEMO_OUT ?= runs/demo

.PHONY: demo test lint clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/nhfleet reference $(DEMO_CONFIG) --out $(DEMO_OUT)/reference
	$(BIN)/nhfleet report $(DEMO_OUT)/reference
	@echo "Open $(DEMO_OUT)/reference/report.md and the PNGs beside it."

test: $(STAMP)
	$(BIN)/python -m pytest -q

lint: $(STAMP)
	$(BIN)/ruff check .

clean:
	rm -rf $(VENV) runs
