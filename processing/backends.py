"""Where the numerical kernels run: the CPU (numba) or a GPU (CuPy). A module of its own,
light to import: the config validates the choice without loading the kernels."""

from __future__ import annotations

from enum import StrEnum
from functools import cache


class ComputeBackend(StrEnum):
    AUTO = "auto"  # the GPU where one is usable, else the CPU
    CPU = "cpu"  # numba
    CUDA = "cuda"  # CuPy


BACKENDS = tuple(ComputeBackend)


@cache
def cuda_available() -> bool:
    """Whether the ``cuda`` backend can run here (CuPy installed and a device present)."""
    try:
        from processing import beamform_cuda
    except ImportError:
        return False
    return beamform_cuda.available()


def resolve_backend(backend: str) -> str:
    """``"cpu"`` or ``"cuda"`` for a requested backend; ValueError when it cannot run."""
    if backend not in BACKENDS:
        raise ValueError(f"backend: {backend!r} is not one of {', '.join(BACKENDS)}")
    if backend == ComputeBackend.AUTO:
        return ComputeBackend.CUDA if cuda_available() else ComputeBackend.CPU
    if backend == ComputeBackend.CUDA and not cuda_available():
        raise ValueError("backend: 'cuda' needs CuPy (pip install '.[gpu]') and an NVIDIA GPU; none found")
    return backend
