"""Channel data from a forward model this project did not write: PyMUST's SIMUS3.

SIMUS3 (D. Garcia, "SIMUS: an open-source simulator for medical ultrasound imaging",
Comput Methods Programs Biomed 218, 2022; PyMUST, the Python port of MUST) computes
pulse-echo spectra of point scatterers for a planar 2-D array in the frequency domain:
each element a baffled rectangle split into far-field sub-elements, its directivity a
sinc of the element's width, the obliquity of a soft baffle, 1/r spreading, optional
attenuation in dB/cm/MHz, its own pulse (a windowed tone burst of ``TXnow`` cycles) and
its own transducer response (a generalized-normal band-pass of ``bandwidth`` percent).
None of that is shared with ``drivers/sim``: only the geometry (element positions, the
scatterers) and the firing law of SPEC section 3.2 are handed over.

Time-zero mapping (docs/spec.md, section 3.5): SIMUS3's time zero is the instant its
first element fires (its delays are >= 0), its pulse is centred on the arrival time
(a zero-phase spectrum). Transmit i's SPEC firing times n_i . p_e / c are passed as
delays ``n_i . p_e / c + s_i`` with ``s_i = -min_e n_i . p_e / c``, so SIMUS3's time
is SPEC time + s_i, and each SPEC sample ``t0_s + k / fs_hz`` is read at SIMUS3 time
``t0_s + k / fs_hz + s_i``. The RF is synthesised here from SIMUS3's spectra at exactly
those times (a direct inverse Fourier sum): SIMUS3's own inverse FFT samples at
``ceil(fs K / fc) fc / K`` Hz, not ``fs``, which would stretch time by up to 1e-3.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import json

import numpy as np

from drivers.sim.simulator import SessionPhysics

BANDWIDTH_PERCENT = 60.0  # pulse-echo -6 dB fractional bandwidth of a lab's 3-4 MHz matrix probe
DB_THRESHOLD = -60.0  # spectral components below this are dropped (SIMUS3's default is -100)


def must_param(physics: SessionPhysics, attenuation_db_cm_mhz: float = 0.0):
    """SIMUS3's PARAM for the session's probe, pulse and medium."""
    from pymust.utils import Param

    probe, seq = physics.probe, physics.sequence
    p = Param()
    p.fc = seq.center_frequency_hz
    p.elements = np.ascontiguousarray(probe.element_positions()[:, :2].T)
    p.width = p.height = probe.element_width_m
    p.bandwidth = BANDWIDTH_PERCENT
    p.TXnow = float(seq.pulse_cycles)
    p.c = seq.sound_speed_m_s
    p.attenuation = attenuation_db_cm_mhz
    p.fs = seq.fs_hz
    return p


def firing_delays_s(physics: SessionPhysics) -> tuple[np.ndarray, np.ndarray]:
    """SIMUS3's delays [n_tx, n_el] (>= 0) and the shift s_i [n_tx] of its time zero from SPEC's."""
    g = physics.geometry
    spec = g.directions @ g.element_pos_m.T / g.sound_speed_m_s  # SPEC 3.2: n_i . p_e / c
    shift = -spec.min(axis=1)
    return spec + shift[:, None], shift


def must_rf(physics: SessionPhysics, points_m: np.ndarray, amplitudes: np.ndarray, attenuation_db_cm_mhz: float = 0.0, tx_apodization: np.ndarray | None = None) -> np.ndarray:
    """SIMUS3's RF of point scatterers on the SPEC receive window, float32 [n_tx, n_el, n_samples].

    ``tx_apodization`` [n_el]: which elements fire (default all, equally), e.g. one alone,
    whose spherical wave has no aperture to diffract from.
    """
    import pymust
    from pymust.utils import Options

    g = physics.geometry
    pts = np.asarray(points_m, dtype=np.float64).reshape(-1, 3)
    rc = np.asarray(amplitudes, dtype=np.float64).reshape(-1)
    delays, shift = firing_delays_s(physics)
    param = must_param(physics, attenuation_db_cm_mhz)
    if tx_apodization is not None:
        param.TXapodization = np.asarray(tx_apodization, dtype=np.float64).reshape(1, -1)
    options = Options()
    options.dBThresh = DB_THRESHOLD
    options.WaitBar = False
    out = np.empty((len(delays), len(g.element_pos_m), g.n_samples), np.float32)
    t_spec = g.t0_s + np.arange(g.n_samples) / g.fs_hz
    for i, d in enumerate(delays):
        _, spectrum = pymust.simus3(pts[:, 0][None], pts[:, 1][None], pts[:, 2][None], rc[None], d[None], copy.deepcopy(param), copy.deepcopy(options))
        f_hz = np.linspace(0.0, 2.0 * param.fc, spectrum.shape[0])  # pfield3's frequency samples
        out[i] = _synthesise(spectrum, f_hz, t_spec + shift[i])
    return out


def _synthesise(spectrum: np.ndarray, f_hz: np.ndarray, t_s: np.ndarray) -> np.ndarray:
    """The real signal SIMUS3's ``irfft(conj(S))`` stands for, at times ``t_s`` [n_el, n_t]."""
    keep = np.abs(spectrum).max(axis=1) > 0
    basis = np.exp(2j * np.pi * np.outer(t_s, f_hz[keep]))  # [n_t, n_f]
    return (basis @ np.conj(spectrum[keep])).real.T.astype(np.float32)


@dataclasses.dataclass(frozen=True)
class IndependentPhysics(SessionPhysics):
    """A session whose channel data SIMUS3 computes: the same scene, motion, bubbles (as
    linear points of ``bubble_rc``), noise and quantization as ``SessionPhysics``."""

    attenuation_db_cm_mhz: float = 0.0
    bubble_rc: float = 1.0

    def render_float(self, volume: int) -> np.ndarray:
        from processing.transforms import apply_pose, invert_pose

        inv = invert_pose(self.poses[volume])
        static = self.static_scatterers
        bubbles, _, _ = self.bubbles(volume)
        pos = np.concatenate([apply_pose(inv, static.positions_m), apply_pose(inv, bubbles) if len(bubbles) else np.empty((0, 3))])
        rc = np.concatenate([static.amplitudes, np.full(len(bubbles), self.bubble_rc)])
        return must_rf(self, pos, rc, self.attenuation_db_cm_mhz)


def must_transmit_field(physics: SessionPhysics, points_m: np.ndarray, window_s: float = 5e-7, n_times: int = 1001) -> np.ndarray:
    """SIMUS3's own transmit field (PFIELD3, one-way) at points [n, 3]: its complex envelope
    where its magnitude peaks within ``n_i . r / c +- window_s``, the ideal plane wave's
    phase taken out, complex128 [n, n_tx]: what ``acoustics.finite_aperture_transmit``'s
    ratio stands for, up to one constant factor (SIMUS3's pulse and normalisation)."""
    import pymust
    from pymust.utils import Options

    g = physics.geometry
    pts = np.asarray(points_m, dtype=np.float64).reshape(-1, 3)
    delays, shift = firing_delays_s(physics)
    out = np.empty((len(pts), len(delays)), np.complex128)
    options = Options()
    options.dBThresh = DB_THRESHOLD
    options.WaitBar = False
    for i, d in enumerate(delays):
        column = lambda a: a.reshape(-1, 1, 1)  # noqa: E731
        _, spectrum, idx = pymust.pfield3(column(pts[:, 0]), column(pts[:, 1]), column(pts[:, 2]), d[None], must_param(physics), False, copy.deepcopy(options))
        f_hz = np.linspace(0.0, 2.0 * physics.sequence.center_frequency_hz, len(idx))[idx]  # pfield3's frequency samples
        spectrum = spectrum.reshape(len(pts), -1)
        for k, r in enumerate(pts):
            ideal = g.directions[i] @ r / g.sound_speed_m_s
            t = ideal + shift[i] + np.linspace(-window_s, window_s, n_times)
            analytic = np.exp(2j * np.pi * np.outer(t, f_hz)) @ np.conj(spectrum[k])
            peak = int(np.argmax(np.abs(analytic)))
            out[k, i] = analytic[peak] * np.exp(-2j * np.pi * g.carrier_hz * (t[peak] - shift[i] - ideal))  # the carrier at the ideal arrival
    return out


def independent_physics(cfg, cls: type[IndependentPhysics] | None = None, **extra) -> IndependentPhysics:
    """The session's physics of ``cfg`` (acquisition.session.simulation.session_physics), with
    SIMUS3's channel data (``cls``: IndependentPhysics or HybridPhysics)."""
    from acquisition.session.simulation import session_physics

    base = session_physics(cfg)
    return (cls or IndependentPhysics)(**{f.name: getattr(base, f.name) for f in dataclasses.fields(base)}, **extra)


@dataclasses.dataclass(frozen=True)
class HybridPhysics(IndependentPhysics):
    """The bubbles' echoes by SIMUS3 (linear points, as bright against the tissue as our
    simulator's bubbles: ``bubble_gain_db`` above a unit scatterer), the tissue around
    them by our simulator. SIMUS3 would take about ten minutes a volume for the paper's
    37 thousand tissue scatterers; the bubbles are what is localized."""

    def render_float(self, volume: int) -> np.ndarray:
        from processing.transforms import apply_pose, invert_pose

        tissue = self._tissue.render_float(volume)
        bubbles, _, _ = self.bubbles(volume)
        if len(bubbles) == 0:
            return tissue
        pos = apply_pose(invert_pose(self.poses[volume]), bubbles)
        return tissue + self.bubble_scale * must_rf(self, pos, np.ones(len(pos)), self.attenuation_db_cm_mhz)

    @property
    def bubble_scale(self) -> float:
        """SIMUS3's RF to ours: a unit point at the field's centre peaks alike in both, times the bubbles' gain."""
        return self._unit_ratio * 10 ** (self.sim.bubble_gain_db / 20.0)

    @functools.cached_property
    def _tissue(self) -> SessionPhysics:
        """Our simulator's session of the same tissue, motion and seed, without bubbles."""
        return self._ours(scene="speckle")

    @functools.cached_property
    def _unit_ratio(self) -> float:
        centre = self.field_centre_m[None]
        ours = self._ours(scene="points", points_m=(tuple(centre[0]),))
        return float(np.abs(ours.render_float(0)).max() / np.abs(must_rf(self, centre, [1.0], self.attenuation_db_cm_mhz)).max())

    def _ours(self, **sim) -> SessionPhysics:
        fields = {f.name: getattr(self, f.name) for f in dataclasses.fields(SessionPhysics)}
        return SessionPhysics(**{**fields, "sim": dataclasses.replace(self.sim, **sim)})


def rerender_recording(src, dst, cls: type[IndependentPhysics] | None = None, progress=None) -> int:
    """A copy of recording ``src`` whose channel data SIMUS3 computed (``cls``) for its own
    config's scene, motion and bubbles; every other frame (config, truth, events) as it
    was. Returns the rf frames replaced."""
    from acquisition.config.recorded import recorded_config
    from recordings import frame
    from recordings.mcap_io import FrameWriter, iter_frames, read_metadata
    from recordings.replay import frame_messages

    cfg = recorded_config(src)
    physics = independent_physics(cfg, cls)
    meta = read_metadata(src)
    rendered: dict[int, dict[str, np.ndarray]] = {}
    replaced = 0
    with FrameWriter(dst, compression=cfg.recording.compression, software_version=f"{meta.get('software_version', 'unknown')}+simus3") as out:
        out.set_session(json.dumps(cfg.to_dict()))
        for m in frame_messages(iter_frames(src)):
            data = m.data
            f = frame.decode(data, verify_crc=False)
            if f.kind == "rf":
                volume = int(f.header["volume"])
                if volume not in rendered:
                    rendered = {volume: physics.render(volume % physics.volumes)}
                    if progress:
                        progress(volume)
                header = {k: v for k, v in f.header.items() if k not in ("dtype", "shape")}
                data = frame.encode(header, rendered[volume][f.header["unit"]])
                replaced += 1
            out.write_frame(m.topic, data, m.log_time_ns, m.publish_time_ns)
    return replaced
