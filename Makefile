# The two set-up commands of the README. Both bootstrap .venv from the repo's own files.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed-stamp
DEMO_CONFIG ?= configs/paper-case1-eq22.toml
DEMO_OUT ?= runs/demo
# e.g. DEMO_RUN_FLAGS="--listen tcp/127.0.0.1:7450" if port 7447 is taken
DEMO_RUN_FLAGS ?=

.PHONY: demo test check lint clean bytecode

$(STAMP): pyproject.toml agents/_cstep.c net/_rounds.c
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

# Every module of the repo compiled to bytecode (only what changed since). An editable
# install leaves the sources uncompiled, and where PYTHONDONTWRITEBYTECODE is set (as on
# this project's machines) each of a fleet's processes compiled them again at its start:
# ~0.5 s of the 3.1 s of a short lockstep run (nhfleet bench's lockstep section).
bytecode: $(STAMP)
	$(BIN)/python -m compileall -q agents bridge net nhfleet > /dev/null

# A paper case through the networked fleet (one OS process per robot, Zenoh, the network
# emulator), its report, and the paper's Figs. 3-7 and 9-13 from the reference solver.
demo: bytecode
	$(BIN)/nhfleet run $(DEMO_CONFIG) --out $(DEMO_OUT)/network $(DEMO_RUN_FLAGS)
	$(BIN)/nhfleet report $(DEMO_OUT)/network
	$(BIN)/nhfleet paper --out $(DEMO_OUT)/paper
	@echo "Open $(DEMO_OUT)/network/report.md (the networked run) and $(DEMO_OUT)/paper/README.md (the paper's figures)."

test: bytecode
	$(BIN)/python -m pytest -q

# The fast inner loop: ruff and every test that starts no fleet, no container, no browser,
# no autopilot and computes nothing long (CONTRIBUTING.md: the markers), on both cores
# (pytest-xdist: -n 2).
check: bytecode
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q -n 2 -m "not fleet and not docker and not browser and not sitl and not slow"

lint: $(STAMP)
	$(BIN)/ruff check .

clean:
	rm -rf $(VENV) runs
