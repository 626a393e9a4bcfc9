"""Simulated phantoms, in the reference frame (the probe frame at volume 0), SI units.

Static scatterers (tissue speckle, the wire, test points) are fixed in the reference
frame; microbubbles flow along vessel centrelines. The probe's motion is applied later,
when a volume is rendered.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

VESSEL_Y, VESSEL_S = 1, 2  # vessel ids of the truth frame (SPEC section 4)
WIRE_TILT_RAD = np.deg2rad(5.0)  # off the grid axis, so the wire does not align with rows
WIRE_SPACING_WAVELENGTHS = 0.1  # points along the wire: a continuous line at lambda/10
BUBBLE_SEED_OFFSET = 7919  # bubble streams draw from their own random stream


@dataclass(frozen=True)
class Scatterers:
    positions_m: np.ndarray  # float64 [n, 3], reference frame
    amplitudes: np.ndarray  # float32 [n], linear reflectivity (a unit point scatterer = 1)


@dataclass(frozen=True)
class Route:
    """One path through a vessel: a centreline polyline [m, 3] (metres)."""

    points_m: np.ndarray

    @property
    def length_m(self) -> float:
        return float(np.sum(np.linalg.norm(np.diff(self.points_m, axis=0), axis=1)))

    def at(self, s_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions and unit tangents at arc lengths ``s_m`` [k]."""
        seg = np.linalg.norm(np.diff(self.points_m, axis=0), axis=1)
        cum = np.concatenate(([0.0], np.cumsum(seg)))
        idx = np.clip(np.searchsorted(cum, s_m, side="right") - 1, 0, seg.size - 1)
        frac = ((s_m - cum[idx]) / seg[idx])[:, None]
        a, b = self.points_m[idx], self.points_m[idx + 1]
        return a + frac * (b - a), (b - a) / seg[idx][:, None]


@dataclass(frozen=True)
class Vessel:
    vessel_id: int
    routes: tuple[Route, ...]  # a bubble follows one route from its inlet to its outlet
    lumen_radius_m: float
    speed_m_s: float
    bubble_spacing_m: float  # mean distance between consecutive bubbles along the flow


def y_vessel() -> Vessel:
    """The Y: a trunk that forks into two branches, in the x-z plane, 10 mm/s."""
    mm = 1e-3
    trunk = [(-3.0, -0.8, 15.0), (-0.5, -0.8, 14.0)]
    up = np.array(trunk + [(3.0, -0.8, 11.5)]) * mm
    down = np.array(trunk + [(3.0, -0.8, 16.0)]) * mm
    return Vessel(VESSEL_Y, (Route(up), Route(down)), lumen_radius_m=0.05 * mm, speed_m_s=10e-3, bubble_spacing_m=2.5 * mm)


def s_vessel() -> Vessel:
    """The S: a straight run along x with an S jog of two 100 um-radius half turns.

    The jog spans 400 um across, under one wavelength (416 um at 3.7 MHz), so it is only
    resolved by super-localisation; 3 mm/s as in the paper. Bubbles are sparse (one per
    4 mm of vessel): at 3 mm/s a bubble dwells ~0.3 s in a lateral resolution cell, so a
    denser train looks like still tissue to any clutter filter over a 1 s session
    (at 1.5 mm spacing every voxel on the path held a bubble two thirds of the time).
    """
    mm = 1e-3
    r, y0, z0 = 0.1, 1.0, 13.0
    theta = np.linspace(0.0, np.pi, 33)
    left_turn = np.stack([r * np.sin(theta), y0 + r - r * np.cos(theta), np.full_like(theta, z0)], axis=1)
    right_turn = np.stack([-r * np.sin(theta), y0 + 3 * r - r * np.cos(theta), np.full_like(theta, z0)], axis=1)
    path = np.concatenate([[(-2.5, y0, z0)], left_turn, right_turn[1:], [(2.5, y0 + 4 * r, z0)]]) * mm
    return Vessel(VESSEL_S, (Route(path),), lumen_radius_m=0.03 * mm, speed_m_s=3e-3, bubble_spacing_m=4.0 * mm)


def bubbles_at(vessels: tuple[Vessel, ...], time_s: float, duration_s: float, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Bubble positions (reference frame) at ``time_s`` for streams lasting ``duration_s``.

    Bubble j of a vessel enters at arc length j * spacing (jittered by +-25%) before
    the start and moves at the vessel's speed; it exists while on its route. Each keeps a
    fixed radial offset inside the lumen (up to 60% of the radius). The draw is a pure
    function of the seed, so any volume can be rendered alone.

    Returns
    -------
    positions_m float64 [n, 3], bubble_ids int64 [n] (unique per session), vessel_ids int64 [n].
    """
    pos, ids, vids = [], [], []
    for v in vessels:
        rng = np.random.default_rng([seed, BUBBLE_SEED_OFFSET, v.vessel_id])
        longest = max(r.length_m for r in v.routes)
        n_bubbles = int(np.ceil((longest + v.speed_m_s * duration_s) / v.bubble_spacing_m)) + 1
        start = -v.speed_m_s * duration_s + v.bubble_spacing_m * (np.arange(n_bubbles) + rng.uniform(-0.25, 0.25, n_bubbles))
        route_of = rng.integers(0, len(v.routes), n_bubbles)
        offset = rng.standard_normal((n_bubbles, 3))
        offset *= (0.6 * v.lumen_radius_m * rng.uniform(0, 1, n_bubbles) ** 0.5 / np.linalg.norm(offset, axis=1))[:, None]
        s = start + v.speed_m_s * time_s
        for k, route in enumerate(v.routes):
            on = (route_of == k) & (s >= 0.0) & (s <= route.length_m)
            if not on.any():
                continue
            centre, tangent = route.at(s[on])
            off = offset[on] - np.sum(offset[on] * tangent, axis=1, keepdims=True) * tangent
            pos.append(centre + off)
            ids.append(v.vessel_id * 100_000 + np.flatnonzero(on))
            vids.append(np.full(on.sum(), v.vessel_id))
    if not pos:
        return np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros(0, np.int64)
    return np.concatenate(pos), np.concatenate(ids).astype(np.int64), np.concatenate(vids).astype(np.int64)


def speckle(depth_m: tuple[float, float], half_width_m: float, density_per_mm3: float, seed: int) -> Scatterers:
    """Fully developed speckle: uniform random positions, Gaussian amplitudes.

    The box extends 0.5 mm past the imaged field laterally, so probe motion never
    uncovers empty tissue at the field's edge.
    """
    rng = np.random.default_rng([seed, 1])
    hw = half_width_m + 0.5e-3
    volume_mm3 = (2 * hw * 1e3) ** 2 * (depth_m[1] - depth_m[0]) * 1e3
    n = int(round(density_per_mm3 * volume_mm3))
    lo = np.array([-hw, -hw, depth_m[0]])
    hi = np.array([hw, hw, depth_m[1]])
    return Scatterers(lo + (hi - lo) * rng.random((n, 3)), rng.standard_normal(n).astype(np.float32))


def wire(depth_m: float, half_width_m: float, wavelength_m: float) -> Scatterers:
    """A thin wire (100 um, far below a wavelength, so a line target) across the field.

    It runs nearly along y at depth ``depth_m``: unit point scatterers every lambda/10,
    dense enough that their echoes merge into a continuous line.
    """
    spacing = WIRE_SPACING_WAVELENGTHS * wavelength_m
    s = np.arange(-half_width_m - 1e-3, half_width_m + 1e-3, spacing)
    pos = np.stack([s * np.sin(WIRE_TILT_RAD), s * np.cos(WIRE_TILT_RAD), np.full_like(s, depth_m)], axis=1)
    return Scatterers(pos, np.ones(s.size, np.float32))


def points(points_m) -> Scatterers:
    p = np.asarray(points_m, dtype=np.float64).reshape(-1, 3)
    return Scatterers(p, np.ones(len(p), np.float32))


def merge(*parts: Scatterers) -> Scatterers:
    return Scatterers(np.concatenate([p.positions_m for p in parts]), np.concatenate([p.amplitudes for p in parts]))
