"""Compile the cuda backend's kernels to PTX without a GPU, and say what the code does.

    python tests/bench/check_ptx.py [--cc 9.0]

Needs numba-cuda and NVVM (``pip install "numba-cuda[cu12]"`` brings both; no GPU, no
driver) and numba's simulator off. It catches what the simulator cannot: a kernel that
numba-cuda does not type or compile, float64 arithmetic slipping into float32 code (a
Python float constant, ``math.floor``'s int, a ``complex()``), and the per-thread local
memory the transmit arrays take. Prints, per kernel, the PTX size, the float64
instructions and the local memory.
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from numba import cuda, types  # noqa: E402

from processing import beamform_cuda  # noqa: E402

SIGNATURES = {
    "_das_kernel": (types.complex64[:, :, ::1], *(types.float32[:, ::1],) * 2, *(types.float32[:, :, :, ::1],) * 2, *(types.float32[::1],) * 3, *(types.float32,) * 5, types.float32[:, :, :, ::1]),
    "_demodulate_kernel": (types.int16[:, ::1], types.complex64[::1], types.float32[::1], types.int64, types.complex64[:, ::1]),
}


def main(argv=None) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--cc", default="9.0", help="compute capability to compile for (default 9.0, the H100's)")
    args = p.parse_args(argv)
    cc = tuple(int(x) for x in args.cc.split("."))
    worst = 0
    for name, signature in SIGNATURES.items():
        ptx, _ = cuda.compile_ptx(getattr(beamform_cuda, name).py_func, signature, cc=cc, fastmath=True)
        f64 = [line.strip() for line in ptx.splitlines() if re.search(r"\.f64\b", line) and not line.strip().startswith("//")]
        local = re.findall(r"\.local \.align \d+ \.b8 \s*\S+\[(\d+)\]", ptx)
        print(f"{name}: sm_{cc[0]}{cc[1]} PTX {len(ptx)} bytes, float64 instructions {len(f64)}, local memory {sum(map(int, local))} bytes per thread")
        for line in f64[:5]:
            print(f"    {line}")
        worst = max(worst, len(f64))
    return 1 if worst else 0


if __name__ == "__main__":
    sys.exit(main())
