"""Where the numerical kernels run: the CPU (numba) or a GPU (numba-cuda). A module of its
own, light to import: the config validates the choice without loading the kernels."""

from __future__ import annotations

from enum import StrEnum
from functools import cache


class ComputeBackend(StrEnum):
    AUTO = "auto"  # the GPU where one is usable, else the CPU
    CPU = "cpu"  # numba
    CUDA = "cuda"  # numba-cuda


BACKENDS = tuple(ComputeBackend)


@cache
def cuda_available() -> bool:
    """Whether the ``cuda`` backend can run here on a GPU: numba-cuda installed and a
    device present (numba's CUDA simulator does not count)."""
    try:
        from processing import beamform_cuda
    except ImportError:
        return False
    return beamform_cuda.available()


def cuda_emulated() -> bool:
    """Whether ``cuda`` runs its kernels in numba's CPU simulator (``NUMBA_ENABLE_CUDASIM=1``,
    for tests where no GPU is): asked for by name only, never chosen by ``auto``."""
    import numba

    return bool(numba.config.ENABLE_CUDASIM)


def resolve_backend(backend: str) -> str:
    """``"cpu"`` or ``"cuda"`` for a requested backend; ValueError when it cannot run."""
    if backend not in BACKENDS:
        raise ValueError(f"backend: {backend!r} is not one of {', '.join(BACKENDS)}")
    if backend == ComputeBackend.AUTO:
        return ComputeBackend.CUDA if cuda_available() else ComputeBackend.CPU
    if backend == ComputeBackend.CUDA and not (cuda_available() or cuda_emulated()):
        raise ValueError("backend: 'cuda' needs numba-cuda (pip install '.[gpu-cuda12]' or '.[gpu-cuda13]') and an NVIDIA GPU; none found")
    return backend


def backend_description(backend: str) -> str:
    """What a resolved backend runs on, for the operator: "cpu (numba)", "cuda (NVIDIA ...)"."""
    if backend != ComputeBackend.CUDA:
        return "cpu (numba)"
    from processing import beamform_cuda

    return f"cuda ({beamform_cuda.device_name()})"
