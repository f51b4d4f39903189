# Every target creates .venv when it is missing and installs the project with its dev extras.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
ARGS   ?=

.PHONY: run sim test bench lint clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

# the main job: the world and 20 robot processes over Zenoh (a peer mesh on loopback)
run: $(STAMP)
	$(BIN)/swarm run --scenario clean --out runs/clean $(ARGS)

# the same scenario in the embedded engine (one process, no network): identical trace, seconds
sim: $(STAMP)
	$(BIN)/swarm sim --scenario clean --out runs/clean-sim $(ARGS)

test: $(STAMP)
	$(BIN)/python -m pytest $(ARGS)

bench: $(STAMP)
	$(BIN)/python bench/bench_embedded.py
	$(BIN)/python bench/bench_distributed.py

lint: $(STAMP)
	$(BIN)/ruff check .

clean:
	rm -rf runs .pytest_cache
