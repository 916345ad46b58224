PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test bench experiments clean

$(BIN)/python:
	$(PY) -m venv $(VENV)

$(STAMP): $(BIN)/python pyproject.toml
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[test]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/python -m apps.track --particles 32 --generations 20 --save recordings/demo.rrd --out recordings/demo_poses.jsonl

test: $(STAMP)
	$(BIN)/python -m pytest

bench: $(STAMP)
	$(BIN)/python -m kernels.bench all --arch cpu

experiments: $(STAMP)
	$(BIN)/python -m pip install -q -e '.[plots]'
	$(BIN)/python -m apps.experiments --quick

clean:
	rm -rf $(VENV) build *.egg-info
