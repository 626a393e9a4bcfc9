"""The GPU backend of :mod:`processing.beamform`: the same delay-and-sum as a numba-cuda kernel.

One thread per voxel, threads laid out with z fastest (SPEC section 1), so neighbouring
threads read neighbouring IQ samples of the same element row and write neighbouring
output. Each thread keeps its transmit delays and phases in local arrays and walks the
elements, exactly as the CPU kernel does (same taper, obliquity, truncating index and
normalisation), so the two backends agree to float32 rounding.

The kernel is Python compiled by numba-cuda. With ``NUMBA_ENABLE_CUDASIM=1`` numba runs
the same source on the CPU instead (one Python thread per GPU thread): that is how the
default test suite checks it on tiny grids where no GPU is (``emulated()``). On a GPU the
channel data are demodulated on the device by CuPy (``cupyx``'s ``resample_poly``, scipy's
filter), and beamformed there without a round trip; emulated, the demodulation runs on
the host. Imported only when the ``cuda`` backend is used: numba-cuda and CuPy are the
optional ``gpu-cuda12`` / ``gpu-cuda13`` extras.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numba import cuda

MAX_TX = 32  # transmit delays and phases live in per-thread local arrays
THREADS = 128
_TWO_PI = np.float32(2.0 * math.pi)
_F32 = numba.float32


@cuda.jit(fastmath=True)
def _das_kernel(iq, el, dirs, xs, ys, zs, t0, fs_iq, f0, inv_c, half_aperture_per_z, out):
    """``out[ix, iy, iz, 0 | 1]`` (real, imaginary) of the compounded voxel, from IQ
    complex64 [n_tx, n_el, n_iq]; every scalar argument float32."""
    nx, ny, nz = xs.shape[0], ys.shape[0], zs.shape[0]
    v = cuda.grid(1)
    if v >= nx * ny * nz:
        return
    iz = v % nz
    iy = (v // nz) % ny
    ix = v // (nz * ny)
    x, y, z = xs[ix], ys[iy], zs[iz]
    n_tx, n_el, n_iq = iq.shape[0], iq.shape[1], iq.shape[2]
    tx_u = cuda.local.array(MAX_TX, numba.float32)
    tx_re = cuda.local.array(MAX_TX, numba.float32)
    tx_im = cuda.local.array(MAX_TX, numba.float32)
    for i in range(n_tx):
        tau = (dirs[i, 0] * x + dirs[i, 1] * y + dirs[i, 2] * z) * inv_c
        tx_u[i] = (tau - t0) * fs_iq
        turns = f0 * tau
        phase = _TWO_PI * (turns - _F32(math.floor(turns)))  # reduced first: float32 keeps its phase
        tx_re[i] = math.cos(phase)
        tx_im[i] = math.sin(phase)
    half = half_aperture_per_z * z
    inv_half2 = _F32(1.0) / (half * half)
    acc_re = _F32(0.0)
    acc_im = _F32(0.0)
    weight = _F32(0.0)
    for e in range(n_el):
        dx = x - el[e, 0]
        dy = y - el[e, 1]
        dz = z - el[e, 2]
        lat2 = dx * dx + dy * dy
        rho2 = lat2 * inv_half2
        if rho2 >= _F32(1.0):
            continue  # outside the f-number aperture: weight 0
        r = math.sqrt(lat2 + dz * dz)
        a = (_F32(1.0) - rho2) * (_F32(1.0) - rho2) * dz / r
        weight += a
        tau = r * inv_c
        rx_u = tau * fs_iq
        turns = f0 * tau
        phase = _TWO_PI * (turns - _F32(math.floor(turns)))
        w_re = a * math.cos(phase)
        w_im = a * math.sin(phase)
        s_re = _F32(0.0)
        s_im = _F32(0.0)
        for i in range(n_tx):
            u = tx_u[i] + rx_u
            k = int(u)  # truncation, as the CPU kernel
            if k < 0 or k >= n_iq - 1:
                continue
            f = u - _F32(k)
            g = _F32(1.0) - f
            p = iq[i, e, k]
            q = iq[i, e, k + 1]
            vr = g * p.real + f * q.real
            vi = g * p.imag + f * q.imag
            s_re += vr * tx_re[i] - vi * tx_im[i]
            s_im += vr * tx_im[i] + vi * tx_re[i]
        acc_re += s_re * w_re - s_im * w_im
        acc_im += s_re * w_im + s_im * w_re
    norm = _F32(1.0) / max(weight, _F32(1e-12))
    out[ix, iy, iz, 0] = acc_re * norm
    out[ix, iy, iz, 1] = acc_im * norm


def emulated() -> bool:
    """Whether numba runs CUDA kernels in its CPU simulator (``NUMBA_ENABLE_CUDASIM=1``)."""
    return bool(numba.config.ENABLE_CUDASIM)


def available() -> bool:
    """Whether a real CUDA device is usable (the simulator does not count)."""
    if emulated():
        return False
    try:
        return bool(cuda.is_available()) and len(cuda.gpus) > 0
    except Exception:  # noqa: BLE001 - a broken driver or toolkit is "no GPU", not a crash
        return False


def device_name() -> str:
    """The GPU the kernels run on, e.g. "NVIDIA H100 80GB HBM3" ("CUDA simulator" emulated)."""
    if emulated():
        return "CUDA simulator"
    name = cuda.get_current_device().name
    return name.decode() if isinstance(name, bytes) else str(name)


def _on_cupy(a) -> bool:
    return type(a).__module__.split(".")[0] == "cupy"


def rf_to_iq(rf, fs_hz: float, center_frequency_hz: float, t0_s: float, decimation: int):
    """:func:`processing.beamform.rf_to_iq` on the device (a CuPy array); emulated, on the
    host (CuPy is not emulated)."""
    if emulated():
        from processing.beamform import rf_to_iq as host_rf_to_iq

        return host_rf_to_iq(rf, fs_hz, center_frequency_hz, t0_s, decimation, backend="cpu")[0]
    import cupy as cp
    from cupyx.scipy.signal import resample_poly

    rf = cp.asarray(rf)
    t = t0_s + cp.arange(rf.shape[-1]) / fs_hz
    mixer = (2.0 * cp.exp(-2j * cp.pi * center_frequency_hz * t)).astype(cp.complex64)
    baseband = rf.astype(cp.float32) * mixer
    if decimation > 1:
        baseband = resample_poly(baseband, 1, decimation, axis=-1)
    return baseband.astype(cp.complex64)


def _to_kernel(a, dtype):
    """``a`` where the kernel reads it: on the device (CuPy arrays stay where they are), or,
    emulated, a host array."""
    if _on_cupy(a):
        import cupy as cp

        return cp.ascontiguousarray(a, dtype)
    a = np.ascontiguousarray(a, dtype)
    return a if emulated() else cuda.to_device(a)


def das(iq, el_pos, dirs, xs, ys, zs, t0_s, fs_iq, f0, inv_c, half_aperture_per_z) -> np.ndarray:
    """The compounded volume complex64 [nx, ny, nz] (host array) from IQ [n_tx, n_el, n_iq]
    (host, or CuPy on the device)."""
    n_tx, n_el, n_iq = iq.shape
    if n_tx > MAX_TX:
        raise ValueError(f"iq: {n_tx} transmits, the cuda backend handles at most {MAX_TX}")
    nx, ny, nz = len(xs), len(ys), len(zs)
    n = nx * ny * nz
    out = np.empty((nx, ny, nz, 2), np.float32) if emulated() else cuda.device_array((nx, ny, nz, 2), np.float32)
    args = [_to_kernel(iq, np.complex64), *(_to_kernel(a, np.float32) for a in (el_pos, dirs, xs, ys, zs))]
    scalars = [np.float32(s) for s in (t0_s, fs_iq, f0, inv_c, half_aperture_per_z)]
    _das_kernel[(n + THREADS - 1) // THREADS, THREADS](*args, *scalars, out)
    host = out if emulated() else out.copy_to_host()
    return np.ascontiguousarray(host.view(np.complex64)[..., 0])
