# The two commands of the README: `make demo` and `make test`. Each sets up .venv first.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: demo test bench stress clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e ".[test]"
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/ulaop demo --out out/demo

# Two workers: the whole-session tests spend much of their time waiting on real-time
# sessions, so two run side by side even on two cores (each has its own ports and names).
test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/python -m pytest -q -n 2

# Not part of test: the zenoh-session tests ten times in a row in a fresh clone (.ci/stress).
stress:
	.ci/stress

bench: $(STAMP)
	$(BIN)/python -m pytest -q -s -m slow tests/bench

clean:
	rm -rf $(VENV) out .pytest_cache
