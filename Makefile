# The two commands of the README. Both build .venv on first use (Python 3.11 and pip only).
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
BIN := $(VENV)/bin
CASE := schedules/teniente_30x15

.PHONY: demo test check-science lint bench bench-quick confusion foreign mine-scale validate clean

# Byte code: pip does not compile the ~7,300 modules it installs (95 s of a 2.6-minute
# install here); Python compiles the ~2,500 that caveflow and its tests import, on first
# import (13 s), and keeps them, for which the commands below must be allowed to write them
# (some machines set PYTHONDONTWRITEBYTECODE: then every process compiled its imports again).
unexport PYTHONDONTWRITEBYTECODE

$(BIN)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet --no-compile -e ".[dev]"
	touch $@

demo: $(BIN)/.installed
	$(BIN)/caveflow run $(CASE) --out out/teniente_30x15
	$(BIN)/caveflow compare schedules/salvador_55 --out out/salvador_55 --realisations 4
	$(BIN)/caveflow diagnose schedules/concealed_demo --out out/concealed_demo --quiet

test: $(BIN)/.installed          # two workers (pytest-xdist), one test handed out at a time: the longest start first, see tests/conftest.py
	$(BIN)/python -m pytest -q -n 2 --maxschedchunk 1 -m "not science"

check-science: $(BIN)/.installed # the slow scientific checks (blind trials of the diagnosis), still asserting
	$(BIN)/python -m pytest -q -n 2 --maxschedchunk 1 -m science --durations=0

lint: $(BIN)/.installed          # style, and core's layers (pyproject.toml, [tool.importlinter])
	$(BIN)/ruff check caveflow core plugins tests benchmarks schedules examples
	$(BIN)/python -m pytest -q -p no:randomly tests/test_layers.py   # lint-imports on the package as installed

bench: $(BIN)/.installed         # speed and memory figures of the README (several minutes)
	$(BIN)/python benchmarks/run.py

bench-quick: $(BIN)/.installed   # the same, small, under a minute
	$(BIN)/python benchmarks/run.py --quick

confusion: $(BIN)/.installed     # the diagnosis's full confusion matrix (5 trials x 5 classes, about an hour)
	$(BIN)/python benchmarks/confusion.py --trials 5 --markdown

foreign: $(BIN)/.installed       # the foreign-form trials (8 laws x 5 seeds + 10 of noise, about 2 h on 2 cores)
	$(BIN)/python benchmarks/foreign.py

mine-scale: $(BIN)/.installed    # the 160 Mt panel's diagnosis, resumable (out/mine_scale; 10-50 h on 2 cores)
	$(BIN)/python benchmarks/mine_scale.py --folder out/mine_scale

validate: $(BIN)/.installed      # the long validation sweeps and their charts (out/validation)
	$(BIN)/python benchmarks/validation.py --quick

clean:
	rm -rf out .pytest_cache
