"""Linear pulse-echo channel data of point scatterers, exactly per SPEC section 3.

A scatterer at r with amplitude A gives, on element e for transmit i,
``A * R_i(r) * D_e(r) * (r_ref / |r - p_e|) * w(t - n_i.r/c - d_i(r) - |r - p_e|/c)``,
carrier phase ``exp(-j 2 pi f0 (n_i.r/c + |r - p_e|/c))``, where w is the echo waveform
(the two-way pulse a(t) for tissue, the Marmottant echo for a bubble), D_e the element
directivity (soft-baffle piston), 1/|r - p_e| the spherical spreading of the echo, and
(d_i, R_i) the transmit field of the finite aperture at r
(:func:`processing.acoustics.finite_aperture_transmit`): its envelope's delay behind the
ideal plane wave and its complex amplitude against it (0 and 1 for the ideal wave, the
SPEC section 3 timing).

Everything is summed on the complex envelope around the carrier f0, so the RF is
``Re{env(t) exp(j 2 pi f0 t)}`` and each contribution is ``coef * e(t - tau)`` with
``coef = A R D / r * exp(-j 2 pi f0 (n.r/c + |r - p|/c))``: the phase, which carries the
timing to a fraction of a nanosecond, is exact, and only the slowly varying envelope e is
sampled.
The phasor factors into a transmit part (per scatterer and transmit) and a receive part
(per scatterer and element), so one sincos serves nine transmits.

Two paths share that geometry:

- many scatterers with the narrow-band two-way pulse (tissue, wire, points): each
  contribution is an impulse ``coef`` at time tau, spread linearly onto the two nearest
  samples (which keeps its centroid exact), and every channel is convolved once with the
  pulse envelope. Two adds per contribution instead of one per pulse sample: with 60
  thousand scatterers, 512 elements and 9 transmits this is what makes a session fit in
  minutes. Linear spreading errs by about (dt/sigma)^2 / 8 = 0.2% of the envelope.
- few scatterers with an arbitrary waveform (bubbles): the waveform's envelope is read
  from a table oversampled 64x per contribution, with no approximation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba as nb
import numpy as np

from processing import acoustics
from processing.fastmath import cis_turns

TABLE_OVERSAMPLING = 64  # waveform table points per receive sample: timing error <= 0.5 ns
REFERENCE_RANGE_M = 0.01  # spreading is normalised to 1 at 10 mm
ELEMENT_BLOCK = 8  # elements per parallel task: scatterer data is reused from cache


@dataclass(frozen=True)
class EchoGeometry:
    """What the receive side needs to know, in SI units."""

    element_pos_m: np.ndarray  # [n_el, 3]
    directions: np.ndarray  # [n_tx, 3]
    sound_speed_m_s: float
    carrier_hz: float
    element_width_m: float
    t0_s: float  # first receive sample
    fs_hz: float
    n_samples: int

    @property
    def wavelength_m(self) -> float:
        return self.sound_speed_m_s / self.carrier_hz


@dataclass(frozen=True)
class EchoWaveform:
    """Complex envelope table of an echo: ``env[j]`` at ``t0_s + j / rate_hz``."""

    env: np.ndarray  # complex64 [n]
    t0_s: float
    rate_hz: float

    @classmethod
    def from_rf(cls, t_s: np.ndarray, rf: np.ndarray, carrier_hz: float, fs_hz: float, oversampling: int = TABLE_OVERSAMPLING) -> EchoWaveform:
        """Tabulate a real echo waveform sampled finely and uniformly on ``t_s``.

        Components at or above half the receive rate are removed first, as the receiver's
        anti-aliasing filter does (raised-cosine roll-off from 0.4 to 0.5 fs).
        """
        dt = t_s[1] - t_s[0]
        spectrum = np.fft.rfft(rf)
        f = np.fft.rfftfreq(rf.size, dt)
        lo, hi = 0.4 * fs_hz, 0.5 * fs_hz
        taper = np.clip((hi - f) / (hi - lo), 0.0, 1.0)
        spectrum *= 0.5 - 0.5 * np.cos(np.pi * taper)
        spectrum[1:] *= 2.0  # analytic signal: drop negative frequencies
        analytic = np.fft.ifft(np.concatenate([spectrum, np.zeros(rf.size - spectrum.size)]))
        base = analytic * np.exp(-2j * np.pi * carrier_hz * t_s)
        rate = fs_hz * oversampling
        grid = np.arange(t_s[0], t_s[-1], 1.0 / rate)
        env = np.interp(grid, t_s, base.real) + 1j * np.interp(grid, t_s, base.imag)
        return cls(env.astype(np.complex64), float(grid[0]), rate)


SCATTER_CHUNK = 256  # scatterers whose receive terms are computed in one vector loop


@nb.njit(inline="always", fastmath=True)
def _receive(px, py, pz, ex, ey, ez, inv_c, f, kw2, r_ref):
    """Receive delay [s] and complex gain (directivity, spreading, phase) of one path
    (:func:`processing.acoustics.element_directivity`)."""
    dx, dy, dz = px - ex, py - ey, pz - ez
    r2 = dx * dx + dy * dy + dz * dz
    inv_r = 1.0 / np.sqrt(r2)
    tau = r2 * inv_r * inv_c
    gain = acoustics.element_directivity(max(dz * inv_r, 0.0), kw2) * r_ref * inv_r
    cos_p, sin_p = cis_turns(f * tau)
    return tau, gain * cos_p, -gain * sin_p


@nb.njit(parallel=True, fastmath=True, cache=True)
def _splat(out, t0_s, fs, f, el_pos, pos, tx_delay, tx_coef, c, kw2, r_ref, block):
    n_tx, n_el, n_t = out.shape
    n_s = pos.shape[0]
    n_blocks = (n_el + block - 1) // block
    # Element blocks in parallel, each thread owning its output rows; the scatterers are
    # streamed in chunks, so their data is reused from cache across the block.
    for b in nb.prange(n_blocks):
        tau = np.empty(SCATTER_CHUNK)
        g_re = np.empty(SCATTER_CHUNK, np.float32)
        g_im = np.empty(SCATTER_CHUNK, np.float32)
        for s0 in range(0, n_s, SCATTER_CHUNK):
            s1 = min(n_s, s0 + SCATTER_CHUNK)
            for e in range(b * block, min(n_el, (b + 1) * block)):
                ex, ey, ez = el_pos[e, 0], el_pos[e, 1], el_pos[e, 2]
                for s in range(s0, s1):  # vectorised: no branches, no libm calls
                    tau[s - s0], g_re[s - s0], g_im[s - s0] = _receive(pos[s, 0], pos[s, 1], pos[s, 2], ex, ey, ez, 1.0 / c, f, kw2, r_ref)
                for s in range(s0, s1):
                    rx = complex(g_re[s - s0], g_im[s - s0])
                    for i in range(n_tx):
                        u = (tx_delay[s, i] + tau[s - s0] - t0_s) * fs
                        j = int(np.floor(u))
                        if j < 0 or j >= n_t - 1:
                            continue
                        w = np.float32(u - j)
                        coef = tx_coef[s, i] * rx
                        out[i, e, j] += coef * (np.float32(1.0) - w)
                        out[i, e, j + 1] += coef * w


@nb.njit(parallel=True, fastmath=True, cache=True)
def _correlate_rows(out, rows, taps):
    """out[c, m] += sum_j taps[j] * rows[c, m + j], float32: one contiguous dot product per
    output, which vectorises."""
    n_rows, n_out = out.shape
    n_taps = taps.shape[0]
    for c in nb.prange(n_rows):
        row, o = rows[c], out[c]
        for m in range(n_out):
            acc = np.float32(0.0)
            for j in range(n_taps):
                acc += taps[j] * row[m + j]
            o[m] += acc


def _convolve_rows(out: np.ndarray, impulses: np.ndarray, kernel: np.ndarray) -> None:
    """out[c, k] += sum_j kernel[j] * impulses[c, k + L - 1 - j] (a 'valid' convolution) of
    complex64 rows with a real kernel, on their interleaved real and imaginary floats: the
    reversed kernel's taps two floats apart (zeros between) serve both parts in one real
    correlation, which vectorises where a complex loop does not."""
    taps = np.zeros(2 * len(kernel) - 1, np.float32)
    taps[0::2] = kernel[::-1]
    _correlate_rows(out.view(np.float32), impulses.view(np.float32), taps)


@nb.njit(parallel=True, fastmath=True, cache=True)
def _taps(out, t0_s, fs, f, el_pos, pos, tx_delay, tx_coef, table, table_t0, oversampling, c, kw2, r_ref, block):
    n_tx, n_el, n_t = out.shape
    n_table = table.shape[0]
    table_rate = fs * oversampling
    n_blocks = (n_el + block - 1) // block
    for b in nb.prange(n_blocks):
        for s in range(pos.shape[0]):
            for e in range(b * block, min(n_el, (b + 1) * block)):
                tau_rx, rx_re, rx_im = _receive(pos[s, 0], pos[s, 1], pos[s, 2], el_pos[e, 0], el_pos[e, 1], el_pos[e, 2], 1.0 / c, f, kw2, r_ref)
                rx = complex(rx_re, rx_im)
                for i in range(n_tx):
                    coef = tx_coef[s, i] * rx
                    # Nearest table point for output sample 0; successive samples are
                    # exactly `oversampling` points apart, so indices stay integral.
                    j0 = int(np.floor((t0_s - tx_delay[s, i] - tau_rx - table_t0) * table_rate + 0.5))
                    k_lo = 0 if j0 >= 0 else (-j0 + oversampling - 1) // oversampling
                    k_hi = min(n_t, (n_table - 1 - j0) // oversampling + 1)
                    for k in range(k_lo, k_hi):
                        out[i, e, k] += coef * table[j0 + k * oversampling]


@nb.njit(parallel=True, fastmath=True, cache=True)
def _transmit_kernel(pos, dirs, amplitudes, field_delay, field_ratio, inv_c, f, tx_delay, tx_coef):
    for s in nb.prange(pos.shape[0]):
        for i in range(dirs.shape[0]):
            tau = (dirs[i, 0] * pos[s, 0] + dirs[i, 1] * pos[s, 1] + dirs[i, 2] * pos[s, 2]) * inv_c
            tx_delay[s, i] = tau + field_delay[s, i]
            cos_p, sin_p = cis_turns(f * tau)
            tx_coef[s, i] = amplitudes[s] * field_ratio[s, i] * complex(cos_p, -sin_p)


@dataclass(frozen=True)
class TransmitAt:
    """The transmit field at each scatterer (:func:`processing.acoustics.finite_aperture_transmit`):
    envelope delay behind the ideal plane wave [s] and complex amplitude against it, [n_s, n_tx]."""

    delay_s: np.ndarray
    ratio: np.ndarray


def _transmit_terms(geometry: EchoGeometry, positions_m: np.ndarray, amplitudes: np.ndarray, field: TransmitAt):
    """Per scatterer and transmit: the envelope's arrival ``n_i . r / c + d_i(r)`` [s] and
    ``A R_i(r) exp(-j 2 pi f0 n_i . r / c)`` (complex64), in parallel."""
    n = len(positions_m)
    tx_delay = np.empty((n, len(geometry.directions)))
    tx_coef = np.empty((n, len(geometry.directions)), np.complex64)
    _transmit_kernel(
        np.ascontiguousarray(positions_m, np.float64), np.ascontiguousarray(geometry.directions, np.float64), np.ascontiguousarray(amplitudes, np.float64),
        np.ascontiguousarray(field.delay_s, np.float64), np.ascontiguousarray(field.ratio, np.complex128), 1.0 / geometry.sound_speed_m_s, geometry.carrier_hz, tx_delay, tx_coef,
    )  # fmt: skip
    return tx_delay, tx_coef


def _common_args(geometry: EchoGeometry):
    """Carrier, element positions and (pi w / lambda)^2 as the kernels take them."""
    kw2 = acoustics.directivity_kw2(geometry.element_width_m, geometry.wavelength_m)
    return geometry.carrier_hz, np.ascontiguousarray(geometry.element_pos_m, np.float64), kw2


def add_pulse_echoes(env_out: np.ndarray, geometry: EchoGeometry, positions_m: np.ndarray, amplitudes: np.ndarray, field: TransmitAt, pulse_cycles: float) -> None:
    """Add the echoes of many linear scatterers (two-way pulse a(t)) to ``env_out``.

    Parameters
    ----------
    env_out : complex64 [n_tx, n_el, n_samples], the complex envelope around the carrier
        at the receive samples ``t0_s + k / fs_hz``; updated in place.
    positions_m : [n_s, 3] probe frame; amplitudes : [n_s]; field : the transmit field there.
    """
    if len(positions_m) == 0:
        return
    g = geometry
    half = int(np.ceil(acoustics.pulse_half_duration_s(g.carrier_hz, pulse_cycles) * g.fs_hz))
    kernel = acoustics.two_way_pulse_envelope(np.arange(-half, half + 1) / g.fs_hz, g.carrier_hz, pulse_cycles).astype(np.float32)
    # Impulse row m sits at t0 - half/fs + m/fs, so output k gathers rows k .. k + 2 half.
    impulses = np.zeros(env_out.shape[:2] + (g.n_samples + 2 * half,), np.complex64)
    tx_delay, tx_coef = _transmit_terms(g, positions_m, amplitudes, field)
    f, el_pos, kw2 = _common_args(g)
    _splat(impulses, g.t0_s - half / g.fs_hz, g.fs_hz, f, el_pos, np.ascontiguousarray(positions_m, np.float64), tx_delay, tx_coef, g.sound_speed_m_s, kw2, REFERENCE_RANGE_M, ELEMENT_BLOCK)
    n_rows = env_out.shape[0] * env_out.shape[1]
    _convolve_rows(env_out.reshape(n_rows, -1), impulses.reshape(n_rows, -1), kernel)


def add_waveform_echoes(env_out: np.ndarray, geometry: EchoGeometry, positions_m: np.ndarray, amplitudes: np.ndarray, field: TransmitAt, waveform: EchoWaveform) -> None:
    """Add the echoes of a few scatterers with an arbitrary waveform (exact table reads).

    Same layout as :func:`add_pulse_echoes`; ``waveform`` is the echo's envelope table
    around the geometry's carrier at ``TABLE_OVERSAMPLING`` times the receive rate.
    """
    if len(positions_m) == 0:
        return
    g = geometry
    oversampling = int(round(waveform.rate_hz / g.fs_hz))
    if abs(oversampling * g.fs_hz - waveform.rate_hz) > 1e-6 * waveform.rate_hz:
        raise ValueError("waveform.rate_hz must be a whole multiple of the receive rate")
    tx_delay, tx_coef = _transmit_terms(g, positions_m, amplitudes, field)
    f, el_pos, kw2 = _common_args(g)
    _taps(
        env_out,
        g.t0_s,
        g.fs_hz,
        f,
        el_pos,
        np.ascontiguousarray(positions_m, np.float64),
        tx_delay,
        tx_coef,
        waveform.env,
        waveform.t0_s,
        oversampling,
        g.sound_speed_m_s,
        kw2,
        REFERENCE_RANGE_M,
        ELEMENT_BLOCK,
    )


@nb.njit(parallel=True, cache=True)
def _real_part(env, c_re, c_im, out):
    for r in nb.prange(env.shape[0]):
        for k in range(env.shape[1]):
            out[r, k] = env[r, k].real * c_re[k] - env[r, k].imag * c_im[k]


def envelope_to_rf(env: np.ndarray, geometry: EchoGeometry) -> np.ndarray:
    """RF float32 [..., n_samples]: ``Re{env(t) exp(j 2 pi f0 t)}`` at the receive samples."""
    t = geometry.t0_s + np.arange(geometry.n_samples) / geometry.fs_hz
    carrier = np.exp(2j * np.pi * geometry.carrier_hz * t)
    out = np.empty(env.shape, np.float32)
    rows = np.ascontiguousarray(env).reshape(-1, env.shape[-1])
    _real_part(rows, carrier.real.astype(np.float32), carrier.imag.astype(np.float32), out.reshape(rows.shape))
    return out
