"""The simulator's physics against hand-derived values (SPEC section 3).

Reference values here are computed from first principles in the test (grid formula,
steering vectors, Pythagoras), never through the functions under test.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.signal import hilbert

from acquisition.config import builtin_config_path, load_config
from acquisition.session.simulation import session_physics
from drivers.sim import scenes
from drivers.sim.simulator import SessionPhysics
from drivers.unit.settings import SimSettings
from processing import acoustics

C = 1540.0
F0 = 3.7e6
PITCH = 3e-4


@pytest.fixture(scope="module")
def paper():
    return load_config(builtin_config_path("paper"))


def physics_for(cfg, **sim) -> SessionPhysics:
    return SessionPhysics(cfg.probe, cfg.sequence, cfg.units, SimSettings(**sim), 1, cfg.receive.depth_m, cfg.receive.half_width_m)


def grid_xy(g: np.ndarray) -> np.ndarray:
    """Element positions straight from SPEC section 2: x = (col - 15.5) p, y = (row - 15.5) p."""
    row, col = np.divmod(np.asarray(g), 32)
    return np.stack([(col - 15.5) * PITCH, (row - 15.5) * PITCH, np.zeros(len(row))], axis=1)


def envelope_peak_times(rf: np.ndarray, t0: float, fs: float) -> tuple[np.ndarray, np.ndarray]:
    """Peak time of each channel's Hilbert envelope (parabola through the log envelope:
    exact for a Gaussian envelope) and the peak value."""
    env = np.abs(hilbert(rf.astype(np.float64), axis=-1))
    k = np.clip(np.argmax(env, axis=-1), 1, rf.shape[-1] - 2)
    idx = np.indices(k.shape)
    log = np.log(np.maximum(env, 1e-12))
    a, b, c = (log[(*idx, k + d)] for d in (-1, 0, 1))
    return t0 + (k + 0.5 * (a - c) / (a - 2 * b + c)) / fs, env.max(axis=-1)


@pytest.mark.parametrize(
    "point",
    [(0.0, 0.0, 0.020), (0.003, -0.002, 0.015), (-0.004, 0.0035, 0.028), (0.001, 0.001, 0.009)],
    ids=["on-axis", "off-axis", "deep-corner", "shallow"],
)
def test_echo_envelope_peaks_at_two_way_travel_time_on_every_channel(paper, point):
    phys = physics_for(paper, scene="points", points_m=(point,), snr_db=90.0)
    seq = paper.sequence
    r = np.asarray(point)
    column = {g: c for c, g in enumerate(paper.probe.elements)}
    clean = phys.render_float(0)
    data = phys.render(0)
    g = phys.geometry
    # the finite aperture's wave reaches r this much behind the ideal n . r / c (its envelope's centroid)
    behind, _ = acoustics.finite_aperture_transmit(r[None], g.directions, g.element_pos_m, C, F0, seq.pulse_cycles, g.element_width_m)
    for unit in paper.units:
        pos = grid_xy(unit.elements)
        exact, _ = envelope_peak_times(clean[:, [column[g] for g in unit.elements]], seq.t0_s, seq.fs_hz)
        measured, peak = envelope_peak_times(data[unit.name], seq.t0_s, seq.fs_hz)
        for i, (ax, ay) in enumerate(seq.angles_rad):
            n = np.array([np.sin(ax), np.sin(ay), np.sqrt(1 - np.sin(ax) ** 2 - np.sin(ay) ** 2)])
            expected = (n @ r + np.linalg.norm(r - pos, axis=1)) / C + behind[0, i]
            # the physics itself, every channel
            assert np.max(np.abs(exact[i] - expected)) * seq.fs_hz < 0.25
            # the int16 data a unit delivers, where the echo stands well above the noise
            clear = peak > 1000
            err = (measured[i] - expected)[clear[i]] * seq.fs_hz
            assert np.max(np.abs(err), initial=0.0) < 0.25, f"unit {unit.name} tx {i}: {np.max(np.abs(err)):.3f} samples"
        assert clear.sum() > 200  # the int16 check saw enough channels to mean something


def test_firing_delays_are_the_plane_wave_projection():
    pos = grid_xy(np.arange(1024))
    ang = np.radians([[10.0, 0.0], [0.0, -10.0], [0.0, 0.0]])
    d = acoustics.firing_delays(acoustics.plane_wave_directions(ang), pos, C)
    np.testing.assert_allclose(d[0], pos[:, 0] * np.sin(np.radians(10)) / C, atol=1e-15)
    np.testing.assert_allclose(d[1], -pos[:, 1] * np.sin(np.radians(10)) / C, atol=1e-15)
    assert np.all(d[2] == 0.0)


def test_plane_wave_direction_matches_spec_formula():
    n = acoustics.plane_wave_directions(np.radians([[10.0, -10.0]]))[0]
    s = np.sin(np.radians(10.0))
    np.testing.assert_allclose(n, [s, -s, np.sqrt(1 - 2 * s * s)])


def test_two_way_pulse_envelope_peaks_at_zero_with_sqrt2_burst_width():
    t = np.linspace(-3e-6, 3e-6, 60001)
    a = acoustics.two_way_pulse(t, F0, 3)
    env = np.abs(hilbert(a))
    assert abs(t[np.argmax(env)]) < 1e-10
    above = t[env >= 0.5 * env.max()]
    # burst FWHM = 3 periods; the two-way pulse is the burst convolved with itself: x sqrt 2
    np.testing.assert_allclose(above[-1] - above[0], np.sqrt(2) * 3 / F0, rtol=2e-3)


def test_grating_lobe_limit_is_about_22_8_degrees():
    s = acoustics.grating_lobe_free_sine(PITCH, F0, C)
    assert np.degrees(np.arcsin(s)) == pytest.approx(np.degrees(np.arcsin(C / F0 / PITCH - 1)), abs=1e-9)
    assert 22.7 < np.degrees(np.arcsin(s)) < 22.9


def test_receive_window_holds_every_echo_of_the_imaged_box(paper):
    seq = paper.sequence
    pos = grid_xy(paper.probe.elements)
    hw, (z0, z1) = paper.receive.half_width_m, paper.receive.depth_m
    g = np.linspace(-hw, hw, 9)
    box = np.array([(x, y, z) for x in g for y in g for z in np.linspace(z0, z1, 7)])
    n = acoustics.plane_wave_directions(np.asarray(seq.angles_rad))
    t = (box @ n.T)[:, :, None] / C + np.linalg.norm(box[:, None, :] - pos[None], axis=2)[:, None, :] / C
    assert t.min() >= seq.t0_s and t.max() <= seq.t0_s + seq.n_samples / seq.fs_hz


def dense_disc(radius_m: float, pitch_m: float) -> np.ndarray:
    """Every site of a square grid inside a disc: an aperture dense enough for Huygens."""
    u = np.arange(-radius_m, radius_m + pitch_m / 2, pitch_m)
    xy = np.array([(x, y) for x in u for y in u if np.hypot(x, y) <= radius_m])
    return np.column_stack([xy, np.zeros(len(xy))])


def test_a_wide_dense_aperture_gives_the_ideal_plane_wave_where_its_wave_is_plane():
    """Huygens by stationary phase: sum_e exp(-j k r_e) / r_e over a dense aperture of
    density rho -> -j lambda rho exp(-j k z) far from the rim, so the ratio to the ideal
    wave is 1 and the arrival is n . r / c; a point outside the insonified prism gets next
    to nothing (only the rim's edge waves)."""
    wl = C / F0
    el = dense_disc(12e-3, wl / 4)
    n = acoustics.plane_wave_directions(np.radians([[0.0, 0.0], [10.0, 0.0]]))
    z = 0.01
    inside = np.array([[0.0, 0.0, z], [0.0, 1e-3, z]])
    delay, ratio = acoustics.finite_aperture_transmit(inside, n, el, C, F0, 3.0, 1e-9)
    # the finite disc's own rim still adds an edge wave 4.6 mm behind: its ripple is a few %
    assert np.abs(np.abs(ratio) - 1.0).max() < 0.1, ratio
    assert np.abs(np.angle(ratio)).max() < 2 * np.pi * 0.03, np.angle(ratio)  # within 3 % of a period
    assert np.abs(delay).max() < 10e-9, delay
    outside = np.array([[20e-3, 0.0, z]])
    _, far = acoustics.finite_aperture_transmit(outside, n[:1], el, C, F0, 3.0, 1e-9)
    assert np.abs(far[0, 0]) < 0.1


def test_the_transmit_table_reads_back_the_field_where_it_was_computed_and_between():
    paper_probe = session_physics(load_config(builtin_config_path("paper")))
    g = paper_probe.geometry
    field = acoustics.TransmitField.over(((-1e-3, 1e-3), (-1e-3, 1e-3), (14e-3, 16e-3)), (2.5e-4, 2.5e-4, 5e-4), g.directions, g.element_pos_m, C, F0, 3.0, g.element_width_m)
    nodes = np.array([[-1e-3, -1e-3, 14e-3], [0.0, 0.0, 15e-3], [1e-3, 1e-3, 16e-3]])
    delay, ratio = field.at(nodes)
    exact_delay, exact_ratio = acoustics.finite_aperture_transmit(nodes, g.directions, g.element_pos_m, C, F0, 3.0, g.element_width_m)
    assert np.abs(delay - exact_delay).max() < 1e-12 and np.abs(ratio - exact_ratio).max() < 1e-5
    between = np.array([[0.1e-3, -0.05e-3, 15.2e-3]])
    d, r = field.at(between)
    ed, er = acoustics.finite_aperture_transmit(between, g.directions, g.element_pos_m, C, F0, 3.0, g.element_width_m)
    assert np.abs(np.angle(r / er)).max() < 2 * np.pi * 0.05  # the phase within 5 % of a period, 1/16 of a wavelength apart
    clamped, _ = field.at(np.array([[5e-3, 0.0, 15e-3]]))  # beyond the table: its face's value
    face, _ = field.at(np.array([[1e-3, 0.0, 15e-3]]))
    assert np.array_equal(clamped, face)


def test_speckle_is_fully_developed(paper):
    """Many scatterers per resolution cell make the echo envelope Rayleigh distributed,
    whose mean / standard deviation is sqrt(pi / (4 - pi)) = 1.91 (Burckhardt 1978)."""
    from dataclasses import replace

    phys = physics_for(paper, scene="speckle", snr_db=60.0)
    phys = replace(phys, depth_m=(0.015, 0.02), half_width_m=3e-3)
    rf = phys.render(0)["A"]
    seq = paper.sequence
    t = seq.t0_s + np.arange(seq.n_samples) / seq.fs_hz
    inside = (t > 2 * 0.0165 / C) & (t < 2 * 0.0185 / C)  # away from the slab's edges
    env = np.abs(hilbert(rf[4].astype(np.float64), axis=-1))[:, inside]
    ratio = env.mean() / env.std()
    assert ratio == pytest.approx(np.sqrt(np.pi / (4 - np.pi)), rel=0.1)


def test_s_vessel_bends_within_less_than_a_wavelength():
    path = scenes.s_vessel().routes[0].points_m
    jog = path[(path[:, 0] > -0.5e-3) & (path[:, 0] < 0.5e-3)]
    assert np.ptp(jog[:, 1]) < C / F0  # 416 um
    assert np.ptp(path[:, 1]) == pytest.approx(0.4e-3, rel=1e-6)


@pytest.mark.parametrize("vessel, speed", [(scenes.y_vessel(), 10e-3), (scenes.s_vessel(), 3e-3)])
def test_bubbles_move_along_their_vessel_at_its_speed(vessel, speed):
    dt = 3e-3
    a_pos, a_id, _ = scenes.bubbles_at((vessel,), 0.5, 1.0, seed=3)
    b_pos, b_id, _ = scenes.bubbles_at((vessel,), 0.5 + dt, 1.0, seed=3)
    common, ia, ib = np.intersect1d(a_id, b_id, return_indices=True)
    assert len(common) >= 1  # the S vessel's bubbles are sparse: one per 4 mm
    step = np.linalg.norm(b_pos[ib] - a_pos[ia], axis=1)
    # on a straight run the step equals v dt; on the S turns a chord is a little shorter
    assert np.median(step) == pytest.approx(speed * dt, rel=0.05)


def test_most_bubbles_are_isolated_in_a_volume(paper):
    phys = SessionPhysics(paper.probe, paper.sequence, paper.units, paper.sim, paper.volumes, paper.receive.depth_m, paper.receive.half_width_m)
    isolated, total = 0, 0
    for k in range(0, paper.volumes, 20):
        pos, _, _ = phys.bubbles(k)
        d = np.linalg.norm(pos[:, None] - pos[None], axis=2) + np.eye(len(pos))
        isolated += int(np.sum(d.min(axis=1) > 1e-3))  # farther apart than a resolution cell
        total += len(pos)
    assert total > 50 and isolated / total > 0.8


def test_bubble_truth_is_in_the_vessels_and_labelled(paper):
    phys = SessionPhysics(paper.probe, paper.sequence, paper.units, paper.sim, paper.volumes, paper.receive.depth_m, paper.receive.half_width_m)
    pose, rows = phys.truth(100)
    assert rows.dtype == np.float32 and rows.shape[1] == 5
    assert set(np.unique(rows[:, 4])) <= {1.0, 2.0}
    for vid, vessel in ((1, scenes.y_vessel()), (2, scenes.s_vessel())):
        pts = rows[rows[:, 4] == vid, :3].astype(np.float64)
        line = np.concatenate([np.linspace(a, b, 200) for r in vessel.routes for a, b in zip(r.points_m[:-1], r.points_m[1:])])
        dist = np.min(np.linalg.norm(pts[:, None] - line[None], axis=2), axis=1)
        assert np.all(dist <= vessel.lumen_radius_m)


def test_marmottant_bubble_echo_differs_from_a_linear_scatterer(paper):
    """The coated bubble's nonlinear, resonant response reshapes its echo: in the receive
    band it rings longer and peaks later than the two-way pulse of a linear scatterer."""

    def received(model):
        w = physics_for(paper, scene="paper", bubble_model=model).bubble_waveform
        t = w.t0_s + np.arange(w.env.size) / w.rate_hz
        env = np.abs(w.env)
        return t, env / env.max()

    t_lin, lin = received("linear")
    t_mar, mar = received("marmottant")
    assert abs(t_lin[np.argmax(lin)]) < 5e-9  # the linear echo is a(t): peak at t = 0
    centroid = lambda t, e: np.sum(t * e**2) / np.sum(e**2)  # noqa: E731
    width = lambda t, e: np.sqrt(np.sum((t - centroid(t, e)) ** 2 * e**2) / np.sum(e**2))  # noqa: E731
    assert centroid(t_mar, mar) > centroid(t_lin, lin) + 20e-9
    assert width(t_mar, mar) > 1.02 * width(t_lin, lin)
