"""The echo of one lipid-coated microbubble, from the Marmottant model.

The simulator places microbubbles of one size (3 um diameter, as in Harput et al., the
project's reference paper, which also takes its bubble signals from the Marmottant model)
in the vessel phantom. Every bubble sees the same transmitted burst, only scaled by the
local field, so the session solves the radial dynamics once for that burst and reuses the
echo for every bubble, delayed to its two-way travel time.

Model (Marmottant et al., "A model for large amplitude oscillations of coated bubbles
accounting for buckling and rupture", J. Acoust. Soc. Am. 118(6):3499-3505, 2005): a
Rayleigh-Plesset equation with a polytropic gas, a first-order radiation-damping
correction, liquid and shell viscosity, and an effective surface tension sigma(R) that
follows the lipid monolayer through buckled, elastic and ruptured states::

    rho (R R'' + 3/2 R'^2) = [P0 + 2 sigma(R0)/R0] (R0/R)^(3 kappa) (1 - 3 kappa R'/c)
                             - P0 - 2 sigma(R)/R - 4 mu R'/R - 4 kappa_s R'/R^2 - p_ac(t)

    sigma(R) = 0                          R <= R_b          (buckled)
             = chi (R^2 / R_b^2 - 1)      R_b < R < R_r     (elastic)
             = sigma_water                R >= R_r          (ruptured)

with R_r = R_b sqrt(1 + sigma_water / chi). The elastic branch rises monotonically from 0
at R_b to sigma_water at R_r, so sigma(R) is exactly that branch clipped to
[0, sigma_water]; the code uses this form.

Functions here are pure: float64 arrays in, float64 arrays out, SI units throughout.
Time zero is the instant the peak of the incident envelope reaches the bubble.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np
from scipy.integrate import solve_ivp

from processing.acoustics import pulse_sigma_s

# The integration must start from rest while the incident envelope is still negligible:
# exp(-5^2/2) = 3.7e-6 of its peak.
EARLIEST_START_SIGMAS = 5.0

# Tight relative tolerance (the brief of the simulator): the echo is later compared across
# pressures for harmonic content, and at 1 kPa the wall moves only ~1e-3 R0, so the
# absolute tolerance is set far below that, relative to R0.
_RTOL = 1e-8
_ATOL_RADIUS_FRACTION = 1e-11


@dataclass(frozen=True)
class ShellParameters:
    """A gas microbubble with a lipid monolayer shell, in its liquid. SI units.

    Parameters
    ----------
    rest_radius_m : float
        R0 [m], equilibrium radius. 1.5e-6 m: the 3 um diameter bubbles of the reference
        paper (Harput et al.).
    shell_elasticity_n_per_m : float
        chi [N/m], elastic compression modulus of the monolayer. 0.55 N/m, Marmottant et
        al. (2005) fit to BR14 (Bracco) bubbles recorded with the Brandaris 128 camera.
    shell_viscosity_kg_per_s : float
        kappa_s [kg/s], surface dilatational viscosity of the monolayer. 7.2e-9 kg/s,
        same source and fit as chi.
    rest_surface_tension_n_per_m : float
        sigma(R0) [N/m], effective tension at rest. 0.02 N/m places the bubble inside the
        elastic regime, between buckling and rupture, so that R_b = R0 / sqrt(1 + sigma(R0)
        / chi). Marmottant et al. show that this initial state (fresh bubbles near
        sigma = 0, aged ones nearer rupture) controls the onset of compression-only
        behaviour; 0.02 N/m is this project's choice, not a fitted value.
    water_surface_tension_n_per_m : float
        sigma_water [N/m], tension of a clean gas-water interface, reached once the shell
        has ruptured. 0.072 N/m (water at about 20-25 C).
    polytropic_exponent : float
        kappa [-], of the gas. 1.07: the value Marmottant et al. (2005) use for the heavy
        perfluorocarbon gas of BR14; SF6 (SonoVue) is close (its heat-capacity ratio is
        about 1.1), and for such slowly conducting heavy gases the compression is nearly
        adiabatic at MHz frequencies.
    ambient_pressure_pa : float
        P0 [Pa], hydrostatic pressure in the liquid: one standard atmosphere.
    liquid_density_kg_per_m3 : float
        rho [kg/m^3], of the surrounding liquid (water / blood-like).
    liquid_viscosity_pa_s : float
        mu [Pa s], of the surrounding liquid. 2 mPa s, twice that of water, is a common
        effective value in coated-bubble simulations: the polytropic law carries no
        thermal loss, and the extra viscosity stands in for it.
    sound_speed_m_s : float
        c [m/s], of the liquid, in the radiation-damping term. 1540 m/s, the tissue value
        used by the rest of the simulator.
    coated : bool
        False for a free (uncoated) bubble: sigma(R) = sigma_water at every radius and
        chi = kappa_s = 0; build one with `ShellParameters.uncoated`.

    Raises
    ------
    ValueError
        Naming the field, if a value is non-finite or outside its physical range.
    """

    rest_radius_m: float = 1.5e-6
    shell_elasticity_n_per_m: float = 0.55
    shell_viscosity_kg_per_s: float = 7.2e-9
    rest_surface_tension_n_per_m: float = 0.02
    water_surface_tension_n_per_m: float = 0.072
    polytropic_exponent: float = 1.07
    ambient_pressure_pa: float = 101325.0
    liquid_density_kg_per_m3: float = 1000.0
    liquid_viscosity_pa_s: float = 0.002
    sound_speed_m_s: float = 1540.0
    coated: bool = True

    def __post_init__(self) -> None:
        for f in fields(self):
            if f.name != "coated" and not math.isfinite(getattr(self, f.name)):
                raise ValueError(f"{f.name}: must be finite, got {getattr(self, f.name)!r}")
        for name in (
            "rest_radius_m",
            "water_surface_tension_n_per_m",
            "polytropic_exponent",
            "ambient_pressure_pa",
            "liquid_density_kg_per_m3",
            "sound_speed_m_s",
        ):
            if getattr(self, name) <= 0.0:
                raise ValueError(f"{name}: must be positive, got {getattr(self, name)!r}")
        for name in ("liquid_viscosity_pa_s", "shell_viscosity_kg_per_s", "rest_surface_tension_n_per_m"):
            if getattr(self, name) < 0.0:
                raise ValueError(f"{name}: must be non-negative, got {getattr(self, name)!r}")
        if self.coated:
            if self.shell_elasticity_n_per_m <= 0.0:
                raise ValueError(f"shell_elasticity_n_per_m: a coated shell needs chi > 0 (got {self.shell_elasticity_n_per_m!r}); use ShellParameters.uncoated() for a free bubble")
            # At rest the shell must lie on the Marmottant curve, 0 <= sigma(R0) <= sigma_water;
            # beyond sigma_water no buckling radius reproduces the rest tension.
            if self.rest_surface_tension_n_per_m > self.water_surface_tension_n_per_m:
                raise ValueError(f"rest_surface_tension_n_per_m: must not exceed water_surface_tension_n_per_m ({self.rest_surface_tension_n_per_m!r} > {self.water_surface_tension_n_per_m!r})")
        else:
            if self.shell_elasticity_n_per_m != 0.0:
                raise ValueError("shell_elasticity_n_per_m: must be 0 for an uncoated bubble")
            if self.shell_viscosity_kg_per_s != 0.0:
                raise ValueError("shell_viscosity_kg_per_s: must be 0 for an uncoated bubble")
            if self.rest_surface_tension_n_per_m != self.water_surface_tension_n_per_m:
                raise ValueError("rest_surface_tension_n_per_m: must equal water_surface_tension_n_per_m for an uncoated bubble")

    @classmethod
    def uncoated(cls, **liquid_and_gas) -> ShellParameters:
        """A free gas bubble: no shell, a clean interface of tension sigma_water.

        Parameters
        ----------
        **liquid_and_gas
            Any field except the shell's own (``shell_elasticity_n_per_m``,
            ``shell_viscosity_kg_per_s``, ``rest_surface_tension_n_per_m``, ``coated``),
            e.g. ``rest_radius_m``.
        """
        shell_fields = {"shell_elasticity_n_per_m", "shell_viscosity_kg_per_s", "rest_surface_tension_n_per_m", "coated"}
        given = shell_fields.intersection(liquid_and_gas)
        if given:
            raise ValueError(f"{sorted(given)[0]}: an uncoated bubble has no shell parameters")
        water = liquid_and_gas.get("water_surface_tension_n_per_m", cls.water_surface_tension_n_per_m)
        return cls(
            shell_elasticity_n_per_m=0.0,
            shell_viscosity_kg_per_s=0.0,
            rest_surface_tension_n_per_m=water,
            coated=False,
            **liquid_and_gas,
        )

    @property
    def buckling_radius_m(self) -> float:
        """R_b = R0 / sqrt(1 + sigma(R0)/chi) [m]; 0 for an uncoated bubble."""
        if not self.coated:
            return 0.0
        return self.rest_radius_m / math.sqrt(1.0 + self.rest_surface_tension_n_per_m / self.shell_elasticity_n_per_m)

    @property
    def rupture_radius_m(self) -> float:
        """R_r = R_b sqrt(1 + sigma_water/chi) [m]; 0 (always ruptured) for an uncoated bubble."""
        if not self.coated:
            return 0.0
        return self.buckling_radius_m * math.sqrt(1.0 + self.water_surface_tension_n_per_m / self.shell_elasticity_n_per_m)

    @property
    def rest_gas_pressure_pa(self) -> float:
        """P0 + 2 sigma(R0)/R0 [Pa]: the Laplace pressure inside the bubble at rest."""
        return self.ambient_pressure_pa + 2.0 * self.rest_surface_tension_n_per_m / self.rest_radius_m


def shell_surface_tension(radius_m: np.ndarray, shell: ShellParameters = ShellParameters()) -> np.ndarray:
    """Effective surface tension sigma(R) [N/m] of the Marmottant (2005) shell.

    Parameters
    ----------
    radius_m : float or array of any shape
        Bubble radius R [m].
    shell : ShellParameters

    Returns
    -------
    float64 array, same shape as `radius_m`: 0 when buckled (R <= R_b),
    chi (R^2/R_b^2 - 1) in the elastic state, sigma_water once ruptured (R >= R_r); a
    constant sigma_water for an uncoated bubble.
    """
    radius = np.asarray(radius_m, dtype=np.float64)
    if not shell.coated:
        return np.full_like(radius, shell.water_surface_tension_n_per_m)
    elastic = shell.shell_elasticity_n_per_m * (radius**2 / shell.buckling_radius_m**2 - 1.0)
    return np.clip(elastic, 0.0, shell.water_surface_tension_n_per_m)


def resonance_frequency(shell: ShellParameters = ShellParameters()) -> float:
    """Small-amplitude (linear) resonance frequency [Hz] of the bubble, undamped.

    Marmottant et al. (2005) linearise their model in the elastic regime, where the
    tension is approximately sigma(R) ~ sigma(R0) + 2 chi (R/R0 - 1), and find::

        f_res = 1/(2 pi R0) sqrt( (1/rho) (3 kappa P0 + (3 kappa - 1) 2 sigma(R0)/R0 + 4 chi/R0) )

    The 4 chi / R0 term is the shell's elastic stiffening. With chi = 0 and
    sigma(R0) = sigma_water this is Minnaert's frequency with surface tension,
    1/(2 pi R0) sqrt((3 kappa (P0 + 2 sigma/R0) - 2 sigma/R0) / rho), which is what an
    uncoated `shell` gets.

    Notes
    -----
    Linearising the quadratic elastic law exactly gives a shell term 4 (chi + sigma(R0)) /
    R0 rather than 4 chi / R0 (the slope of chi R^2/R_b^2 at R0 is 2 (chi + sigma(R0))/R0);
    the two agree when sigma(R0) << chi. For the default shell the exact form is 0.7 %
    higher. Damping (liquid and shell viscosity, radiation) lowers the frequency of free
    ringing below f_res: by about 2 % for the default shell.

    Parameters
    ----------
    shell : ShellParameters

    Returns
    -------
    float, Hz.
    """
    r0 = shell.rest_radius_m
    kappa = shell.polytropic_exponent
    stiffness_pa = 3.0 * kappa * shell.ambient_pressure_pa + (3.0 * kappa - 1.0) * 2.0 * shell.rest_surface_tension_n_per_m / r0 + 4.0 * shell.shell_elasticity_n_per_m / r0
    return math.sqrt(stiffness_pa / shell.liquid_density_kg_per_m3) / (2.0 * math.pi * r0)


def transmit_pulse(t: np.ndarray, pressure_pa: float, center_frequency_hz: float, cycles: float) -> np.ndarray:
    """Incident pressure p_ac(t) [Pa] of the transmitted Gaussian tone burst at the bubble.

    p_ac(t) = P exp(-t^2 / (2 sigma_t^2)) cos(2 pi f0 t), with sigma_t = cycles /
    (f0 2 sqrt(2 ln 2)): the envelope's full width at half maximum spans `cycles` periods,
    the reading of "3 cycle Gaussian pulses" shared with `processing.acoustics`.

    Parameters
    ----------
    t : float array, any shape
        Time [s]; 0 is the arrival of the envelope peak.
    pressure_pa : float
        P [Pa], peak of the envelope. Positive p_ac compresses the bubble.
    center_frequency_hz : float
        f0 [Hz].
    cycles : float
        Envelope FWHM in periods of f0.

    Returns
    -------
    float64 array, same shape as `t`, Pa.
    """
    _check_pulse(pressure_pa, center_frequency_hz, cycles)
    t = np.asarray(t, dtype=np.float64)
    sigma_t = pulse_sigma_s(center_frequency_hz, cycles)
    return pressure_pa * np.exp(-0.5 * (t / sigma_t) ** 2) * np.cos(2.0 * np.pi * center_frequency_hz * t)


def bubble_radius(
    t: np.ndarray,
    pressure_pa: float,
    center_frequency_hz: float,
    cycles: float,
    shell: ShellParameters = ShellParameters(),
    *,
    initial_radius_m: float | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Radius R, wall velocity R' and acceleration R'' of the bubble driven by the burst.

    Solves the Marmottant equation (module docstring) with scipy's LSODA, which switches
    to a stiff (BDF) method if the dynamics call for it, at rtol = 1e-8 and an absolute
    tolerance of 1e-11 R0 (1e-11 R0 2 pi f for the velocity, f the larger of f0 and
    `resonance_frequency`). The bubble starts at rest,
    R = R0 and R' = 0, at t[0]; R'' is then evaluated from the equation itself at the
    solution points rather than differentiated numerically.

    Parameters
    ----------
    t : float array [n_samples]
        Uniformly sampled, increasing time axis [s]; t = 0 is the arrival of the incident
        envelope peak. It must start no later than -5 sigma_t, so that the bubble is still
        at rest when the pulse reaches it.
    pressure_pa : float
        Peak incident pressure P [Pa] (see `transmit_pulse`); 0 leaves the bubble undriven.
    center_frequency_hz : float
        f0 [Hz].
    cycles : float
        Envelope FWHM in periods of f0.
    shell : ShellParameters
    initial_radius_m : float, optional, keyword-only
        Radius at t[0] [m] instead of R0, with R' = 0: with `pressure_pa` = 0 this gives the
        bubble's free oscillation about R0.

    Returns
    -------
    (R [m], R' [m/s], R'' [m/s^2]), each float64 [n_samples].

    Raises
    ------
    ValueError
        Naming the argument, for a bad time axis or pulse.
    RuntimeError
        If the integrator fails (e.g. an inertial collapse at extreme pressure).
    """
    _check_pulse(pressure_pa, center_frequency_hz, cycles)
    t = _checked_time_axis(t, center_frequency_hz, cycles)
    r0 = shell.rest_radius_m
    if initial_radius_m is None:
        initial_radius_m = r0
    elif not (math.isfinite(initial_radius_m) and initial_radius_m > 0.0):
        raise ValueError(f"initial_radius_m: must be positive and finite, got {initial_radius_m!r}")

    sigma_t = pulse_sigma_s(center_frequency_hz, cycles)
    omega0 = 2.0 * math.pi * center_frequency_hz
    rhs = _wall_motion(shell, float(pressure_pa), omega0, sigma_t)

    # The fastest motion is at the drive or at the bubble's own resonance; capping the step
    # well below either period keeps the solver from stepping over the pulse while the
    # bubble is still quiet before it.
    fastest_hz = max(center_frequency_hz, resonance_frequency(shell))
    velocity_scale = r0 * 2.0 * math.pi * fastest_hz
    solution = solve_ivp(
        rhs,
        (t[0], t[-1]),
        (float(initial_radius_m), 0.0),
        method="LSODA",
        t_eval=t,
        rtol=_RTOL,
        atol=(_ATOL_RADIUS_FRACTION * r0, _ATOL_RADIUS_FRACTION * velocity_scale),
        max_step=0.1 / fastest_hz,
    )
    if not solution.success or solution.y.shape[1] != t.size:
        raise RuntimeError(f"bubble_radius: the radial dynamics did not integrate: {solution.message}")
    radius, velocity = solution.y
    if np.any(radius <= 0.0):
        raise RuntimeError("bubble_radius: the bubble collapsed to zero radius; the model does not hold there")

    p_ac = transmit_pulse(t, pressure_pa, center_frequency_hz, cycles)
    acceleration = _wall_acceleration(radius, velocity, shell_surface_tension(radius, shell), p_ac, shell)
    return radius, velocity, acceleration


def marmottant_echo(
    t: np.ndarray,
    pressure_pa: float,
    center_frequency_hz: float,
    cycles: float,
    shell: ShellParameters = ShellParameters(),
    distance_m: float = 1e-3,
) -> np.ndarray:
    """Pressure p_s(t) [Pa] radiated by the bubble, at `distance_m` from its centre.

    The liquid around a radially pulsating sphere is an incompressible potential flow,
    whose pressure at distance d is P0 + rho (R^2 R'' + 2 R R'^2)/d - rho R^4 R'^2/(2 d^4).
    Far from the bubble (d >> R) only the 1/d term survives; without P0 it is the
    scattered pressure::

        p_s(t) = rho (R^2 R'' + 2 R R'^2) / d

    It has no static part: a bubble at rest (R' = R'' = 0) radiates nothing, which is why
    the integration starts at rest several sigma_t before the pulse (`bubble_radius`).
    At another range r the echo is this times d / r (spherical spreading).

    Parameters
    ----------
    t, pressure_pa, center_frequency_hz, cycles, shell
        As for `bubble_radius`.
    distance_m : float
        d [m], from the bubble centre; must exceed the bubble radius by far.

    Returns
    -------
    float64 [n_samples], Pa.
    """
    if not (math.isfinite(distance_m) and distance_m > 0.0):
        raise ValueError(f"distance_m: must be positive and finite, got {distance_m!r}")
    radius, velocity, acceleration = bubble_radius(t, pressure_pa, center_frequency_hz, cycles, shell)
    return shell.liquid_density_kg_per_m3 * (radius**2 * acceleration + 2.0 * radius * velocity**2) / distance_m


def _wall_acceleration(radius, velocity, surface_tension, p_ac, shell: ShellParameters):
    """R'' from the Marmottant equation; works on Python floats and on numpy arrays alike.

    Written once with plain arithmetic so that the integrator (scalars, where numpy's
    per-call overhead would dominate) and the output evaluation (arrays) share it.
    """
    r0 = shell.rest_radius_m
    kappa = shell.polytropic_exponent
    gas = shell.rest_gas_pressure_pa * (r0 / radius) ** (3.0 * kappa) * (1.0 - 3.0 * kappa * velocity / shell.sound_speed_m_s)
    wall_pressure = (
        gas - shell.ambient_pressure_pa - 2.0 * surface_tension / radius - 4.0 * shell.liquid_viscosity_pa_s * velocity / radius - 4.0 * shell.shell_viscosity_kg_per_s * velocity / radius**2 - p_ac
    )
    return wall_pressure / (shell.liquid_density_kg_per_m3 * radius) - 1.5 * velocity**2 / radius


def _wall_motion(shell: ShellParameters, pressure_pa: float, omega0: float, sigma_t: float):
    """dy/dt for y = (R, R'), driven by the Gaussian burst, for `solve_ivp`."""
    water = shell.water_surface_tension_n_per_m
    if shell.coated:
        chi = shell.shell_elasticity_n_per_m
        inv_rb2 = 1.0 / shell.buckling_radius_m**2

        def tension(radius: float) -> float:
            return min(max(chi * (radius * radius * inv_rb2 - 1.0), 0.0), water)

    else:

        def tension(radius: float) -> float:
            return water

    def rhs(time: float, y: np.ndarray) -> tuple[float, float]:
        radius, velocity = y.tolist()
        envelope = math.exp(-0.5 * (time / sigma_t) ** 2)
        p_ac = pressure_pa * envelope * math.cos(omega0 * time)
        return velocity, _wall_acceleration(radius, velocity, tension(radius), p_ac, shell)

    return rhs


def _check_pulse(pressure_pa: float, center_frequency_hz: float, cycles: float) -> None:
    if not (math.isfinite(pressure_pa) and pressure_pa >= 0.0):
        raise ValueError(f"pressure_pa: must be non-negative and finite, got {pressure_pa!r}")
    if not (math.isfinite(center_frequency_hz) and center_frequency_hz > 0.0):
        raise ValueError(f"center_frequency_hz: must be positive and finite, got {center_frequency_hz!r}")
    if not (math.isfinite(cycles) and cycles > 0.0):
        raise ValueError(f"cycles: must be positive and finite, got {cycles!r}")


def _checked_time_axis(t: np.ndarray, center_frequency_hz: float, cycles: float) -> np.ndarray:
    t = np.asarray(t, dtype=np.float64)
    if t.ndim != 1 or t.size < 2:
        raise ValueError(f"t: must be a 1-D time axis of at least 2 samples, got shape {t.shape}")
    if not np.all(np.isfinite(t)):
        raise ValueError("t: must be finite")
    steps = np.diff(t)
    if steps[0] <= 0.0 or not np.allclose(steps, steps[0], rtol=1e-6, atol=0.0):
        raise ValueError("t: must be uniformly sampled and increasing")
    earliest = -EARLIEST_START_SIGMAS * pulse_sigma_s(center_frequency_hz, cycles)
    if t[0] > earliest:
        raise ValueError(f"t: must start by -{EARLIEST_START_SIGMAS:g} sigma_t = {earliest:.3e} s so the bubble is at rest when the pulse arrives, got t[0] = {t[0]:.3e} s")
    return t
