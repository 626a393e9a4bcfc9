#!/usr/bin/env bash
# The GPU figures in one short run (well under 5 minutes) on a machine with an NVIDIA GPU:
# the GPU tests, then the beamforming benchmark on the cuda backend beside the CPU one.
# Installs nothing: run it from an environment that already has the project and CuPy
# (pip install -e ".[test,gpu]"); PYTHON picks the interpreter.
set -euo pipefail
cd "$(dirname "$0")/../.."
PYTHON=${PYTHON:-python}
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
"$PYTHON" -c "import cupy; print('cupy', cupy.__version__, 'devices', cupy.cuda.runtime.getDeviceCount())"
timeout 150 "$PYTHON" -m pytest -q -m gpu -rs tests/
timeout 120 "$PYTHON" tests/bench/bench_beamform.py --backend cuda --runs 50 --no-peers
