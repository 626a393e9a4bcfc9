# The two commands of the README: `make demo` and `make test`. Each sets up .venv first.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
RUNTIME := $(VENV)/.runtime
STAMP  := $(VENV)/.installed

.PHONY: demo test bench stress clean gpu-wheels

# What the demo needs, without byte-compiling every installed module up front (Python
# compiles the few it imports): 20 s instead of 33 on 2 cores, from pip's cache.
$(RUNTIME): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --no-compile -e .
	touch $(RUNTIME)

$(STAMP): $(RUNTIME)
	$(BIN)/pip install --quiet -e ".[test]"
	touch $(STAMP)

demo: $(RUNTIME)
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

# What tests/bench/gpu_check.sh needs on a GPU image that lacks it, as wheels for that
# image's Python (3.12 on the lab's CUDA image), into .whl/ (git-ignored) to carry along.
GPU_PYTHON_VERSION ?= 3.12
gpu-wheels:
	$(PYTHON) -m pip download --quiet --no-deps --only-binary=:all: --python-version $(GPU_PYTHON_VERSION) --implementation cp \
		--platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 -d .whl "isal>=1.6"

bench: $(STAMP)
	$(BIN)/python -m pytest -q -s -m slow tests/bench

clean:
	rm -rf $(VENV) out .pytest_cache
