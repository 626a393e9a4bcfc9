#!/usr/bin/env bash
# The GPU figures in one short run (well under 5 minutes): the device, the cuda backend's
# tests, then the beamforming benchmark on it beside the CPU's plain DAS.
#
#   tests/bench/gpu_check.sh           on a machine with an NVIDIA GPU
#   EMULATE=1 tests/bench/gpu_check.sh here, with numba's CUDA simulator on tiny grids
#
# It needs the image's numba-cuda (either CUDA major), numpy, scipy and pytest, and
# none of zenoh, mcap or pyuff-ustb (the tests and the benchmark here do not import them).
# The one dependency such an image lacks, isal, travels as a wheel: `make gpu-wheels`
# puts it in .whl/ (git-ignored; carry it), and this script installs what .whl/ holds
# into a private folder first. PYTHON picks the interpreter (default python3).
set -euo pipefail
cd "$(dirname "$0")/../.."
PYTHON=${PYTHON:-python3}
if compgen -G ".whl/*.whl" >/dev/null; then
    "$PYTHON" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/ulaop-gpu-site .whl/*.whl
    export PYTHONPATH=/tmp/ulaop-gpu-site
fi
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
if [[ "${EMULATE:-0}" == 1 ]]; then
    export NUMBA_ENABLE_CUDASIM=1
    grid=(2 2 3) runs=1 elements=4
else
    nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
    grid=(48 48 128) runs=50 elements=512
fi
"$PYTHON" - <<'EOF'
import numba, numpy
from processing import backends
print(f"numba {numba.__version__}, numpy {numpy.__version__}, cuda backend usable: {backends.cuda_available()}, emulated: {backends.cuda_emulated()}")
print("device:", backends.backend_description(backends.resolve_backend("cuda")))
EOF
# --noconftest: the suite's conftest starts zenoh nodes' helpers; these tests need none of it
timeout 200 "$PYTHON" -m pytest -q --noconftest -p no:cacheprovider -rs tests/test_beamform.py
timeout 90 "$PYTHON" tests/bench/bench_beamform.py --backend cuda --runs "$runs" --no-peers --grid "${grid[@]}" --elements "$elements"
