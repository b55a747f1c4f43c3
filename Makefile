# The two commands of the README: `make demo` and `make test`. Each builds .venv itself.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
CONFIG ?= config/default.yaml
DURATION ?= 20
OUTPUT ?= runs/demo-$(shell date +%Y%m%d-%H%M%S)

.PHONY: demo test lint bench venv clean

venv: $(STAMP)

$(STAMP): requirements.txt setup.py package.xml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -r requirements.txt
	$(BIN)/python -m pip install --quiet --no-deps -e .
	touch $(STAMP)

# The main job: the ROS 2 node graph, one process per node, in real time, recorded to a run directory.
demo: $(STAMP)
	$(BIN)/hydraulic-ftc launch --config $(CONFIG) --mode realtime --duration $(DURATION) --output $(OUTPUT)

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest

bench: $(STAMP)
	$(BIN)/python benchmarks/offline_sim.py
	$(BIN)/python benchmarks/kernel_calls.py
	$(BIN)/python benchmarks/graph_timing.py

clean:
	rm -rf $(VENV) runs .pytest_cache .ruff_cache
