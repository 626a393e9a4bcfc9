"""The GPU backend of :mod:`processing.beamform`: the same delay-and-sum as a CuPy raw kernel.

One thread per voxel, threads laid out with z fastest (SPEC section 1), so neighbouring
threads read neighbouring IQ samples of the same element row and write neighbouring
output. Each thread keeps its transmit delays and phases in registers and walks the
elements, exactly as the CPU kernel does (same taper, obliquity, truncating index and
normalisation), so the two backends agree to float32 rounding. Imported only when the
``cuda`` backend is used: CuPy is the optional ``gpu`` extra.
"""

from __future__ import annotations

from functools import cache

import cupy as cp
import numpy as np

MAX_TX = 32  # transmit delays and phases live in per-thread registers
THREADS = 128

_SOURCE = r"""
#define MAX_TX %(max_tx)d
extern "C" __global__ void das(
    const float2* __restrict__ iq, const float* __restrict__ el, const float* __restrict__ dirs,
    const float* __restrict__ xs, const float* __restrict__ ys, const float* __restrict__ zs,
    const int nx, const int ny, const int nz, const int n_tx, const int n_el, const int n_iq,
    const float t0, const float fs_iq, const float f0, const float inv_c, const float half_aperture_per_z,
    float2* __restrict__ out)
{
    const int v = blockIdx.x * blockDim.x + threadIdx.x;
    if (v >= nx * ny * nz) return;
    const int iz = v %% nz, iy = (v / nz) %% ny, ix = v / (nz * ny);
    const float x = xs[ix], y = ys[iy], z = zs[iz];
    float tx_u[MAX_TX], tx_re[MAX_TX], tx_im[MAX_TX];
    for (int i = 0; i < n_tx; ++i) {
        const float tau = (dirs[3 * i] * x + dirs[3 * i + 1] * y + dirs[3 * i + 2] * z) * inv_c;
        tx_u[i] = (tau - t0) * fs_iq;
        float turns = f0 * tau;
        turns -= floorf(turns);
        sincospif(2.0f * turns, &tx_im[i], &tx_re[i]);
    }
    const float half = half_aperture_per_z * z;
    const float inv_half2 = 1.0f / (half * half);
    float acc_re = 0.0f, acc_im = 0.0f, weight = 0.0f;
    for (int e = 0; e < n_el; ++e) {
        const float dx = x - el[3 * e], dy = y - el[3 * e + 1], dz = z - el[3 * e + 2];
        const float lat2 = dx * dx + dy * dy;
        const float rho2 = lat2 * inv_half2;
        if (rho2 >= 1.0f) continue;  // outside the f-number aperture: weight 0
        const float r = sqrtf(lat2 + dz * dz);
        const float a = (1.0f - rho2) * (1.0f - rho2) * dz / r;
        weight += a;
        const float tau = r * inv_c;
        const float rx_u = tau * fs_iq;
        float turns = f0 * tau;
        turns -= floorf(turns);
        float w_im, w_re;
        sincospif(2.0f * turns, &w_im, &w_re);
        w_re *= a;
        w_im *= a;
        float s_re = 0.0f, s_im = 0.0f;
        for (int i = 0; i < n_tx; ++i) {
            const float u = tx_u[i] + rx_u;
            const int k = (int)u;  // truncation, as the CPU kernel
            if (k < 0 || k >= n_iq - 1) continue;
            const float f = u - (float)k, g = 1.0f - f;
            const float2* row = iq + ((size_t)i * n_el + e) * n_iq;
            const float2 p = __ldg(row + k), q = __ldg(row + k + 1);
            const float vr = g * p.x + f * q.x, vi = g * p.y + f * q.y;
            s_re += vr * tx_re[i] - vi * tx_im[i];
            s_im += vr * tx_im[i] + vi * tx_re[i];
        }
        acc_re += s_re * w_re - s_im * w_im;
        acc_im += s_re * w_im + s_im * w_re;
    }
    const float norm = 1.0f / fmaxf(weight, 1e-12f);
    out[v] = make_float2(acc_re * norm, acc_im * norm);
}
"""


@cache
def _kernel() -> cp.RawKernel:
    return cp.RawKernel(_SOURCE % {"max_tx": MAX_TX}, "das")


def available() -> bool:
    """Whether a CUDA device is usable (CuPy imported, at least one device)."""
    try:
        return cp.cuda.runtime.getDeviceCount() > 0
    except cp.cuda.runtime.CUDARuntimeError:
        return False


def rf_to_iq(rf, fs_hz: float, center_frequency_hz: float, t0_s: float, decimation: int):
    """:func:`processing.beamform.rf_to_iq` on the device; returns a CuPy array."""
    from cupyx.scipy.signal import resample_poly

    rf = cp.asarray(rf)
    t = t0_s + cp.arange(rf.shape[-1]) / fs_hz
    mixer = (2.0 * cp.exp(-2j * cp.pi * center_frequency_hz * t)).astype(cp.complex64)
    baseband = rf.astype(cp.float32) * mixer
    if decimation > 1:
        baseband = resample_poly(baseband, 1, decimation, axis=-1)
    return baseband.astype(cp.complex64)


def _f32(a):
    return cp.ascontiguousarray(cp.asarray(a, cp.float32))


def das(iq, el_pos, dirs, xs, ys, zs, t0_s, fs_iq, f0, inv_c, half_aperture_per_z) -> np.ndarray:
    """The compounded volume complex64 [nx, ny, nz] (host array) from IQ [n_tx, n_el, n_iq]."""
    n_tx, n_el, n_iq = iq.shape
    if n_tx > MAX_TX:
        raise ValueError(f"iq: {n_tx} transmits, the cuda backend handles at most {MAX_TX}")
    nx, ny, nz = xs.size, ys.size, zs.size
    out = cp.empty((nx, ny, nz), cp.complex64)
    n = nx * ny * nz
    _kernel()(
        ((n + THREADS - 1) // THREADS,),
        (THREADS,),
        (
            cp.ascontiguousarray(cp.asarray(iq, cp.complex64)),
            *(_f32(a) for a in (el_pos, dirs, xs, ys, zs)),
            np.int32(nx),
            np.int32(ny),
            np.int32(nz),
            np.int32(n_tx),
            np.int32(n_el),
            np.int32(n_iq),
            np.float32(t0_s),
            np.float32(fs_iq),
            np.float32(f0),
            np.float32(inv_c),
            np.float32(half_aperture_per_z),
            out,
        ),
    )
    return cp.asnumpy(out)
