"""The GPU backend of :mod:`processing.beamform`: the same delay-and-sum as a numba-cuda kernel.

One thread per voxel, threads laid out with z fastest (SPEC section 1), so neighbouring
threads read neighbouring IQ samples of the same element row and write neighbouring
output. Each thread keeps its transmit delays and phases in local arrays and walks the
elements, exactly as the CPU kernel does (same taper, obliquity, truncating index and
normalisation), so the two backends agree to float32 rounding.

The block is demodulated on the device too (:func:`_demodulate_kernel`, the CPU's filter,
one thread per IQ sample), so it is uploaded once, as int16, and its IQ never leaves the
device. The kernels are Python compiled by numba-cuda. With ``NUMBA_ENABLE_CUDASIM=1``
numba runs the same source on the CPU instead (one Python thread per GPU thread): that is
how the default test suite checks them on tiny inputs where no GPU is (``emulated()``).
Imported only when the ``cuda`` backend is used: numba-cuda is the optional
``gpu-cuda12`` / ``gpu-cuda13`` extra.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numba
import numpy as np
from numba import cuda

if TYPE_CHECKING:
    from processing.beamform import BeamformGeometry

MAX_TX = 32  # transmit delays and phases live in per-thread local arrays
THREADS = 128
_TWO_PI = np.float32(2.0 * math.pi)
_F32 = numba.float32


@cuda.jit(fastmath=True)
def _das_kernel(iq, el, dirs, tx_delay, tx_phase, xs, ys, zs, t0, fs_iq, f0, inv_c, half_aperture_per_z, out):
    """``out[ix, iy, iz, 0 | 1]`` (real, imaginary) of the compounded voxel, from IQ
    complex64 [n_tx, n_el, n_iq] and the transmit timing [n_tx, nx, ny, nz] (the CPU
    kernel's ``TransmitTiming``); every scalar argument float32."""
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
        tx_u[i] = (tau + tx_delay[i, ix, iy, iz] - t0) * fs_iq
        turns = f0 * tau + tx_phase[i, ix, iy, iz]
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


@cuda.jit(fastmath=True)
def _demodulate_kernel(rf, mixer, taps, decimation, out):
    """:func:`processing.beamform._demodulate` with one thread per output sample ``out[r, k]``
    (k fastest): the mixing is done on the fly, as each input sample is read by few taps."""
    rows, n = rf.shape
    n_out = out.shape[1]
    t = cuda.grid(1)
    if t >= rows * n_out:
        return
    r = t // n_out
    k = t - r * n_out
    half = (taps.shape[0] - 1) // 2
    first = k * decimation - half
    acc_re = _F32(0.0)
    acc_im = _F32(0.0)
    for j in range(max(0, -first), min(taps.shape[0], n - first)):
        s = first + j
        w = taps[j] * _F32(rf[r, s])
        acc_re += w * mixer[s].real
        acc_im += w * mixer[s].imag
    out[r, k] = complex(acc_re, acc_im)


def _on_device(a) -> bool:
    return hasattr(a, "copy_to_host") or hasattr(a, "__cuda_array_interface__")


def _to_kernel(a, dtype):
    """``a`` on the device (a device array stays where it is)."""
    return a if _on_device(a) else cuda.to_device(np.ascontiguousarray(a, dtype))


def _blocks(n: int) -> int:
    return (n + THREADS - 1) // THREADS


def _rows(rf) -> np.ndarray:
    rows = np.ascontiguousarray(np.asarray(rf).reshape(-1, rf.shape[-1]))
    return rows if rows.dtype in (np.int16, np.float32) else rows.astype(np.float32)


def rf_to_iq(rf, mixer: np.ndarray, taps: np.ndarray, decimation: int):
    """:func:`processing.beamform.rf_to_iq` on the device: the block uploaded once, its IQ
    complex64 [..., n_iq] left there (a numba device array) for :func:`das`."""
    rows = _rows(rf)
    out = cuda.device_array((rows.shape[0], -(-rows.shape[1] // decimation)), np.complex64)
    _demodulate_kernel[_blocks(out.size), THREADS](cuda.to_device(rows), cuda.to_device(mixer), cuda.to_device(taps), decimation, out)
    return out.reshape(*rf.shape[:-1], out.shape[1])


def _scalars(geometry: BeamformGeometry) -> list:
    return [np.float32(v) for v in geometry.kernel_scalars()]


def das(iq, geometry: BeamformGeometry) -> np.ndarray:
    """The compounded volume complex64 [nx, ny, nz] (host array) from IQ [n_tx, n_el, n_iq]
    (host, or on the device from :func:`rf_to_iq`)."""
    if iq.shape[0] > MAX_TX:
        raise ValueError(f"iq: {iq.shape[0]} transmits, the cuda backend handles at most {MAX_TX}")
    out = cuda.device_array((*geometry.grid.shape, 2), np.float32)
    args = [_to_kernel(iq, np.complex64), *(cuda.to_device(a) for a in geometry.kernel_arrays(np.float32))]
    _das_kernel[_blocks(out.size // 2), THREADS](*args, *_scalars(geometry), out)
    return np.ascontiguousarray(out.copy_to_host().view(np.complex64)[..., 0])


class DeviceBeamformer:
    """Blocks of one shape to volumes on one grid, with what does not change per block set
    up once: the geometry, the filter and the mixer on the device, the block's, the IQ's and
    the volume's device buffers, a page-locked (pinned) host buffer for the block in and
    one for the volume out (copies from and to pinned memory run at the bus's full rate and
    asynchronously), and one stream on which each block's upload, the two kernels and the
    download are queued, so the host waits once per block.

    ``staging`` is the pinned block buffer: a caller that assembles its block into it
    saves one host copy. Not thread-safe (one block at a time, as the processing node's
    worker calls it)."""

    def __init__(self, block_shape: tuple[int, int, int], dtype, mixer, taps, geometry: BeamformGeometry):
        n_tx, n_el, n_samples = block_shape
        decimation = geometry.decimation
        if n_tx > MAX_TX:
            raise ValueError(f"block: {n_tx} transmits, the cuda backend handles at most {MAX_TX}")
        self.decimation = decimation
        self.stream = cuda.stream()
        self.staging = cuda.pinned_array(block_shape, dtype)
        self._block = cuda.device_array((n_tx * n_el, n_samples), dtype)
        self._iq = cuda.device_array((n_tx * n_el, -(-n_samples // decimation)), np.complex64)
        self._out = cuda.device_array((*geometry.grid.shape, 2), np.float32)
        self._host_out = cuda.pinned_array(self._out.shape, np.float32)
        self._mixer, self._taps = cuda.to_device(mixer), cuda.to_device(taps)
        self._geometry = [cuda.to_device(a) for a in geometry.kernel_arrays(np.float32)]
        self._scalars = _scalars(geometry)

    def __call__(self, rf) -> np.ndarray:
        """The compounded volume complex64 [nx, ny, nz] of one block [n_tx, n_el, n]."""
        if rf is not self.staging:
            self.staging[...] = rf
        s = self.stream
        self._block.copy_to_device(self.staging.reshape(self._block.shape), stream=s)
        _demodulate_kernel[_blocks(self._iq.size), THREADS, s](self._block, self._mixer, self._taps, self.decimation, self._iq)
        iq = self._iq.reshape(self.staging.shape[0], self.staging.shape[1], self._iq.shape[1])
        _das_kernel[_blocks(self._out.size // 2), THREADS, s](iq, *self._geometry, *self._scalars, self._out)
        self._out.copy_to_host(self._host_out, stream=s)
        s.synchronize()
        return self._host_out.view(np.complex64)[..., 0].copy()
