"""Specifications of the microbubble echo (drivers.sim.bubble), checked against independent
computations: a hand-linearised Marmottant oscillator solved in the frequency domain,
Minnaert's frequency, and spectra and zero crossings measured on the output."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.signal import hilbert

from drivers.sim.bubble import (
    ShellParameters,
    bubble_radius,
    marmottant_echo,
    resonance_frequency,
    shell_surface_tension,
    transmit_pulse,
)

F0_HZ = 3.7e6  # the reference paper's centre frequency
CYCLES = 3.0
FS_HZ = 16 * 15.625e6  # the simulator's oversampled rate
SIGMA_T_S = CYCLES / (F0_HZ * 2.0 * math.sqrt(2.0 * math.log(2.0)))


def _time_axis(end_s: float = 4e-6, start_sigmas: float = 6.0) -> np.ndarray:
    start = -start_sigmas * SIGMA_T_S
    return start + np.arange(int(round((end_s - start) * FS_HZ))) / FS_HZ


def _band_energy(p: np.ndarray, lo_hz: float, hi_hz: float) -> float:
    spectrum = np.abs(np.fft.rfft(p, 8 * p.size)) ** 2
    freqs = np.fft.rfftfreq(8 * p.size, 1.0 / FS_HZ)
    return float(spectrum[(freqs >= lo_hz) & (freqs < hi_hz)].sum())


def _second_harmonic_db(p: np.ndarray) -> float:
    """Energy within f0 +- f0/2 around 2 f0, relative to that around f0 [dB]."""
    fundamental = _band_energy(p, 0.5 * F0_HZ, 1.5 * F0_HZ)
    second = _band_energy(p, 1.5 * F0_HZ, 2.5 * F0_HZ)
    return 10.0 * math.log10(second / fundamental)


def _upward_zero_crossings(t: np.ndarray, x: np.ndarray) -> np.ndarray:
    i = np.flatnonzero((x[:-1] < 0.0) & (x[1:] >= 0.0))
    return t[i] - x[i] * (t[i + 1] - t[i]) / (x[i + 1] - x[i])


def _free_ringing(shell: ShellParameters, relative_kick: float):
    t = _time_axis(end_s=3e-6)
    r0 = shell.rest_radius_m
    radius, _, _ = bubble_radius(t, 0.0, F0_HZ, CYCLES, shell, initial_radius_m=r0 * (1.0 + relative_kick))
    return t, radius / r0 - 1.0


def _minnaert_with_surface_tension_hz(shell: ShellParameters) -> float:
    r0, kappa, sigma = shell.rest_radius_m, shell.polytropic_exponent, shell.water_surface_tension_n_per_m
    stiffness = 3.0 * kappa * (shell.ambient_pressure_pa + 2.0 * sigma / r0) - 2.0 * sigma / r0
    return math.sqrt(stiffness / shell.liquid_density_kg_per_m3) / (2.0 * math.pi * r0)


# --- the incident pulse and the shell law ---------------------------------------------


def test_transmit_pulse_peaks_at_zero_with_a_fwhm_of_the_cycle_count():
    half_width = 0.5 * CYCLES / F0_HZ
    t = np.array([0.0, -half_width, half_width])
    p = transmit_pulse(t, 1e5, F0_HZ, CYCLES)
    envelope = p / np.cos(2.0 * np.pi * F0_HZ * t)
    assert p.dtype == np.float64
    np.testing.assert_allclose(envelope, [1e5, 0.5e5, 0.5e5], rtol=1e-12)


def test_surface_tension_follows_buckled_elastic_and_ruptured_states():
    shell = ShellParameters()
    chi, sigma0, water = 0.55, 0.02, 0.072
    r_b = shell.rest_radius_m / math.sqrt(1.0 + sigma0 / chi)
    r_r = r_b * math.sqrt(1.0 + water / chi)
    radii = np.array([0.5 * r_b, r_b, shell.rest_radius_m, r_r, 2.0 * r_r])
    np.testing.assert_allclose(shell_surface_tension(radii, shell), [0.0, 0.0, sigma0, water, water], atol=1e-15)
    assert shell.buckling_radius_m == pytest.approx(r_b, rel=1e-14)
    assert shell.rupture_radius_m == pytest.approx(r_r, rel=1e-14)


def test_uncoated_bubble_has_the_clean_water_tension_at_every_radius():
    shell = ShellParameters.uncoated()
    radii = shell.rest_radius_m * np.array([0.3, 1.0, 3.0])
    np.testing.assert_array_equal(shell_surface_tension(radii, shell), 0.072)


# --- equilibrium and linear regime ----------------------------------------------------


@pytest.mark.parametrize("shell", [ShellParameters(), ShellParameters.uncoated()], ids=["coated", "uncoated"])
def test_bubble_without_a_pulse_stays_at_its_rest_radius(shell):
    t = _time_axis()
    radius, velocity, _ = bubble_radius(t, 0.0, F0_HZ, CYCLES, shell)
    assert np.max(np.abs(radius / shell.rest_radius_m - 1.0)) < 1e-12
    assert np.max(np.abs(marmottant_echo(t, 0.0, F0_HZ, CYCLES, shell))) < 1e-9


def test_echo_at_1_kpa_doubles_when_the_pressure_doubles():
    t = _time_axis()
    p1 = marmottant_echo(t, 1e3, F0_HZ, CYCLES)
    p2 = marmottant_echo(t, 2e3, F0_HZ, CYCLES)
    assert np.max(np.abs(p2 - 2.0 * p1)) < 0.01 * np.max(np.abs(p2))


def test_echo_at_1_kpa_is_dominated_by_the_fundamental():
    assert _second_harmonic_db(marmottant_echo(_time_axis(), 1e3, F0_HZ, CYCLES)) < -30.0


def test_echo_at_1_kpa_matches_the_linearised_marmottant_oscillator():
    # Independent derivation: with R = R0 + x, |x| << R0, the equation becomes
    #   rho R0 x'' + B x' + K x = -p_ac,
    #   K = [3 kappa Pg0 + 4 (chi + sigma0)/R0 - 2 sigma0/R0] / R0   (d sigma/dR = 2 chi R0/R_b^2)
    #   B = 3 kappa Pg0 / c + 4 mu / R0 + 4 kappa_s / R0^2,
    # and p_s = rho R0^2 x'' / d; solved here by FFT on a zero-padded axis.
    shell = ShellParameters()
    r0, kappa, sigma0, chi = shell.rest_radius_m, 1.07, 0.02, 0.55
    rho, distance = 1000.0, 1e-3
    pg0 = 101325.0 + 2.0 * sigma0 / r0
    stiffness = (3.0 * kappa * pg0 + 4.0 * (chi + sigma0) / r0 - 2.0 * sigma0 / r0) / r0
    damping = 3.0 * kappa * pg0 / 1540.0 + 4.0 * 0.002 / r0 + 4.0 * 7.2e-9 / r0**2

    t = _time_axis()
    n = 4 * t.size
    omega = 2.0 * np.pi * np.fft.rfftfreq(n, 1.0 / FS_HZ)
    incident = np.fft.rfft(transmit_pulse(t, 1e3, F0_HZ, CYCLES), n)
    x = -incident / (stiffness - rho * r0 * omega**2 + 1j * omega * damping)
    expected = np.fft.irfft(rho * r0**2 * (-(omega**2)) * x / distance, n)[: t.size]

    echo = marmottant_echo(t, 1e3, F0_HZ, CYCLES, shell, distance_m=distance)
    assert np.max(np.abs(echo - expected)) < 0.01 * np.max(np.abs(expected))


def test_echo_falls_off_as_one_over_distance():
    t = _time_axis()
    near = marmottant_echo(t, 1e5, F0_HZ, CYCLES, distance_m=1e-3)
    far = marmottant_echo(t, 1e5, F0_HZ, CYCLES, distance_m=5e-3)
    np.testing.assert_allclose(far, near / 5.0, rtol=1e-12, atol=1e-12 * np.max(np.abs(near)))


# --- nonlinear regime -----------------------------------------------------------------


def test_second_harmonic_grows_with_pressure():
    t = _time_axis()
    quiet = _second_harmonic_db(marmottant_echo(t, 1e3, F0_HZ, CYCLES))
    loud = _second_harmonic_db(marmottant_echo(t, 3e5, F0_HZ, CYCLES))
    assert loud > quiet + 10.0


def test_free_bubble_at_300_kpa_expands_more_than_it_compresses():
    # Rayleigh-Plesset asymmetry: the gas stiffens as (R0/R)^(3 kappa) under compression
    # and the inertia of the liquid carries the wall further outward.
    shell = ShellParameters.uncoated()
    radius, _, _ = bubble_radius(_time_axis(), 3e5, F0_HZ, CYCLES, shell)
    r0 = shell.rest_radius_m
    assert radius.max() - r0 > 1.2 * (r0 - radius.min())


def test_shell_resting_near_buckling_compresses_more_than_it_expands():
    # Marmottant et al. (2005), "compression-only" behaviour: sigma(R0) = 0.02 N/m lies much
    # closer to buckling (R_b = 0.982 R0) than to rupture (R_r = 1.045 R0), so the stiff
    # elastic band gives way first on compression and the buckled shell then offers no
    # tension. The default shell shows it at 100 kPa; a shell resting near rupture does not.
    t = _time_axis()
    for sigma0, compression_wins in ((0.02, True), (0.06, False)):
        shell = ShellParameters(rest_surface_tension_n_per_m=sigma0)
        radius, _, _ = bubble_radius(t, 1e5, F0_HZ, CYCLES, shell)
        expansion = radius.max() - shell.rest_radius_m
        compression = shell.rest_radius_m - radius.min()
        assert bool(compression > 1.2 * expansion) == compression_wins
        assert bool(expansion > 1.2 * compression) != compression_wins


# --- free oscillation -----------------------------------------------------------------


def test_kicked_coated_bubble_rings_at_its_resonance_and_decays_at_the_linear_rate():
    shell = ShellParameters()
    t, x = _free_ringing(shell, 2e-3)  # stays inside the elastic band (0.982 R0 .. 1.045 R0)
    crossings = _upward_zero_crossings(t, x)[:4]
    ringing_hz = 1.0 / np.mean(np.diff(crossings))
    assert ringing_hz == pytest.approx(resonance_frequency(shell), rel=0.05)

    # Successive maxima decay as exp(-gamma T); gamma = B / (2 rho R0) with B as in the
    # linearised oscillator above.
    r0, pg0 = 1.5e-6, 101325.0 + 2.0 * 0.02 / 1.5e-6
    gamma = (3.0 * 1.07 * pg0 / 1540.0 + 4.0 * 0.002 / r0 + 4.0 * 7.2e-9 / r0**2) / (2.0 * 1000.0 * r0)
    peaks = [x[(t >= a) & (t < b)].max() for a, b in zip(crossings[:-1], crossings[1:])]
    measured_gamma = -np.mean(np.diff(np.log(peaks))) * ringing_hz
    assert measured_gamma == pytest.approx(gamma, rel=0.1)


def test_uncoated_bubble_rings_at_minnaert_frequency_with_surface_tension():
    shell = ShellParameters.uncoated()
    minnaert = _minnaert_with_surface_tension_hz(shell)
    assert resonance_frequency(shell) == pytest.approx(minnaert, rel=1e-12)
    t, x = _free_ringing(shell, 2e-3)
    ringing_hz = 1.0 / np.mean(np.diff(_upward_zero_crossings(t, x)[:5]))
    assert ringing_hz == pytest.approx(minnaert, rel=0.05)


def test_shell_elasticity_raises_the_resonance_above_the_free_bubble():
    # The 4 chi / R0 term: the 3 um coated bubble resonates near 4.6 MHz, the free one near 2.5 MHz.
    assert resonance_frequency(ShellParameters()) == pytest.approx(4.56e6, rel=0.01)
    assert resonance_frequency(ShellParameters.uncoated()) == pytest.approx(2.46e6, rel=0.01)


# --- causality ------------------------------------------------------------------------


@pytest.mark.parametrize("pressure_pa", [1e3, 3e5])
def test_echo_is_silent_before_the_pulse_and_peaks_within_a_few_periods_after_it(pressure_pa):
    t = _time_axis()
    echo = marmottant_echo(t, pressure_pa, F0_HZ, CYCLES)
    assert np.max(np.abs(echo[t < -5.0 * SIGMA_T_S])) < 1e-4 * np.max(np.abs(echo))
    peak_s = t[np.argmax(np.abs(hilbert(echo)))]
    assert 0.0 <= peak_s <= 3.0 / F0_HZ


# --- argument checks ------------------------------------------------------------------


def test_time_axis_that_starts_after_the_pulse_has_arrived_is_refused():
    with pytest.raises(ValueError, match=r"^t:"):
        bubble_radius(_time_axis(start_sigmas=4.0), 1e5, F0_HZ, CYCLES)


def test_non_uniform_time_axis_is_refused():
    t = _time_axis()
    t[10] += 0.3 / FS_HZ
    with pytest.raises(ValueError, match=r"^t:"):
        marmottant_echo(t, 1e5, F0_HZ, CYCLES)


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"rest_radius_m": -1e-6}, "rest_radius_m"),
        ({"shell_elasticity_n_per_m": 0.0}, "shell_elasticity_n_per_m"),
        ({"rest_surface_tension_n_per_m": 0.08}, "rest_surface_tension_n_per_m"),
        ({"liquid_viscosity_pa_s": float("nan")}, "liquid_viscosity_pa_s"),
    ],
)
def test_unphysical_shell_is_refused_naming_the_field(kwargs, field):
    with pytest.raises(ValueError, match=f"^{field}:"):
        ShellParameters(**kwargs)


def test_uncoated_bubble_takes_no_shell_parameters():
    with pytest.raises(ValueError, match="^shell_elasticity_n_per_m:"):
        ShellParameters.uncoated(shell_elasticity_n_per_m=0.55)


def test_negative_pressure_and_distance_are_refused():
    t = _time_axis()
    with pytest.raises(ValueError, match="^pressure_pa:"):
        marmottant_echo(t, -1.0, F0_HZ, CYCLES)
    with pytest.raises(ValueError, match="^distance_m:"):
        marmottant_echo(t, 1e5, F0_HZ, CYCLES, distance_m=0.0)
