"""SIMUS3 (PyMUST), a forward model we did not write, against SPEC section 3's timing.

The convention mapping of docs/spec.md section 3.5 is checked where SIMUS3's physics has
nothing to add to the timing: one element fires (its SPEC firing time), so the wave that
reaches the point is that element's spherical wave, and the echo must land at
``n_i . p_a / c + |r - p_a| / c + |r - p_e| / c`` on every element e, for every transmit
(each has its own shift of SIMUS3's time zero). With the whole aperture firing, SIMUS3's
plane wave is a finite, sparse aperture's: its arrival departs from ``n_i . r / c`` by
tens of nanoseconds (docs/results.md), which is physics, not convention.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.signal import hilbert

from acquisition.config import load_config
from acquisition.session.simulation import session_physics
from processing import acoustics
from tests.independent import IndependentPhysics, must_rf, must_transmit_field


def independent(config: str = "acquisition/configs/phantom.toml") -> IndependentPhysics:
    base = session_physics(load_config(config))
    return IndependentPhysics(**{f.name: getattr(base, f.name) for f in dataclasses.fields(base)})


def envelope_peak(rf: np.ndarray, oversampling: int = 64) -> float:
    """The envelope's peak [samples] of a real signal, band-limited interpolation."""
    n = len(rf)
    spectrum = np.fft.fft(hilbert(rf.astype(np.float64)))
    fine = np.abs(np.fft.ifft(np.concatenate([spectrum[: n // 2], np.zeros(n * (oversampling - 1), complex), spectrum[n // 2 :]])))
    k = int(np.argmax(fine))
    y0, y1, y2 = fine[k - 1 : k + 2]
    return (k + 0.5 * (y0 - y2) / (y0 - 2 * y1 + y2)) / oversampling


def test_the_echo_of_a_point_on_axis_lands_at_the_spec_time():
    physics = independent()
    g = physics.geometry
    point = np.array([0.0, 0.0, 15e-3])
    centre = int(np.argmin(np.linalg.norm(g.element_pos_m[:, :2], axis=1)))
    alone = np.zeros(len(g.element_pos_m))
    alone[centre] = 1.0
    rf = must_rf(physics, point[None], [1.0], tx_apodization=alone)
    receivers = [centre, 100, 300, len(g.element_pos_m) - 1]  # the centre to the rim
    errors = []
    for i, n in enumerate(g.directions):
        for e in receivers:
            p_a, p_e = g.element_pos_m[centre], g.element_pos_m[e]
            spec_s = n @ p_a / g.sound_speed_m_s + (np.linalg.norm(point - p_a) + np.linalg.norm(point - p_e)) / g.sound_speed_m_s
            errors.append(envelope_peak(rf[i, e]) - (spec_s - g.t0_s) * g.fs_hz)
    assert np.max(np.abs(errors)) < 0.05, np.round(errors, 3)
    # every transmit's echo at its own place: the shift of SIMUS3's time zero is per transmit
    assert np.ptp([envelope_peak(rf[i, centre]) for i in range(len(g.directions))]) > 0.5


def test_the_independent_session_renders_int16_per_unit_with_the_echo_where_spec_puts_it():
    physics = independent()
    halves = physics.render(0)
    assert set(halves) == {u.name for u in physics.units}
    for u in physics.units:
        assert halves[u.name].dtype == np.int16 and halves[u.name].shape == (len(physics.geometry.directions), 256, physics.geometry.n_samples)
    # the brightest sample of the 0-degree transmit lies within the pulse of a phantom point's SPEC echo time
    g = physics.geometry
    straight = int(np.argmin(np.abs(g.directions[:, 0]) + np.abs(g.directions[:, 1])))
    unit = physics.units[0]
    rf = halves[unit.name][straight].astype(np.float64)
    pos = physics.probe.element_positions()[physics.probe.array_indices(unit.elements)]
    points = np.asarray(physics.sim.points_m)
    tau = (points[:, None, 2] + np.linalg.norm(points[:, None, :] - pos[None], axis=-1)) / g.sound_speed_m_s  # [points, channels]
    peak = np.argmax(np.abs(rf), axis=1)
    nearest = np.min(np.abs(peak[None, :] - (tau - g.t0_s) * g.fs_hz), axis=0)
    assert np.median(nearest) < 3.0  # samples: a pulse half-length is ~8


def test_the_finite_aperture_transmit_model_agrees_with_simus3s_field():
    """The carrier's lag behind the ideal plane wave, from our model of the sparse
    aperture's field (acoustics.finite_aperture_transmit) and from SIMUS3's PFIELD3, at
    points over the paper's box: up to one constant (the two pulses' own phase), they
    agree where the wave is strong; the lag itself is a sizeable part of a period."""
    physics = independent()
    g = physics.geometry
    rng = np.random.default_rng(24)
    points = np.column_stack([rng.uniform(-3.5e-3, 3.5e-3, 16), rng.uniform(-2e-3, 2.5e-3, 16), rng.uniform(10.5e-3, 17.5e-3, 16)])
    _, ours = acoustics.finite_aperture_transmit(points, g.directions, g.element_pos_m, g.sound_speed_m_s, g.carrier_hz, physics.sequence.pulse_cycles, g.element_width_m)
    theirs = must_transmit_field(physics, points)
    ratio = (theirs / ours).ravel()
    constant = np.median(ratio.real) + 1j * np.median(ratio.imag)
    apart = np.abs(np.angle(ratio / constant)) / (2 * np.pi)  # turns
    strong = np.abs(ours).ravel() > 0.5
    assert strong.sum() > 60
    assert np.median(apart) < 0.01 and apart[strong].max() < 0.05, (np.median(apart), apart[strong].max())
    lag = np.abs(np.angle(ours)).ravel() / (2 * np.pi)
    assert np.percentile(lag, 90) > 0.05  # what a beamformer assuming the ideal wave gets wrong
