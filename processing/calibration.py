"""The localizer's calibration: from its raw estimates to positions, measured on a phantom.

The localizer reads a bubble's lateral position at the envelope's peak and its depth at
the leading edge (the onset, where the envelope first reaches a fraction of its peak):
raw estimates that a point phantom maps to positions. What a lab measures, and the
simulator's phantoms stand in for (``ulaop calibrate``):

- ``onset_offset_m``: the depth from the onset to the point, and ``axial_scale``, how
  depth measured grows with true depth (sound speed, the image's axial stretch): a
  point at depth z has its onset at (z - onset_offset_m) / axial_scale;
- ``lateral_scale``: the same for x and y, about the array's axis;
- ``echo_delay_s``: how much later a bubble's echo sets in than a linear point's (the
  agent's ring-up under the lab's pulse), which a wire or point phantom does not show: a
  lab measures it once per agent and pulse, e.g. from bubbles in a tube of known depth
  (or optically), and the bubble's image moves along :func:`processing.acoustics.delay_shift`
  by it;
- ``correction_*``: what offset and scales cannot express, a bias that changes with
  position (a finite aperture's transmit field, a lens, the receive aperture at the
  field's edge: docs/results.md). Each axis gets a polynomial of total degree
  ``correction_degree`` in the position normalised to ``correction_box_m`` (the phantom
  points' bounding box, mapped to [-1, 1]; clamped there, so the correction stays bounded
  outside the box), added after offset and scales.

Positions are in m in the probe frame (SPEC section 1), float64 [n, 3].
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field, replace

import numpy as np

MAX_DEGREE = 3
POINTS_PER_TERM = 2  # a fit needs this many points per coefficient of an axis, or it fits noise


def _check(rule, why: str) -> dict:
    return {"check": rule, "why": why}


@dataclass(frozen=True)
class Calibration:
    onset_offset_m: float = field(default=0.0, metadata=_check(lambda v: -2e-3 <= v <= 2e-3, "within 2 mm"))
    axial_scale: float = field(default=1.0, metadata=_check(lambda v: 0.8 <= v <= 1.25, "within 20 %"))
    lateral_scale: float = field(default=1.0, metadata=_check(lambda v: 0.8 <= v <= 1.25, "within 20 %"))
    echo_delay_s: float = field(default=0.0, metadata=_check(lambda v: -1e-6 <= v <= 1e-6, "within 1 us"))
    correction_degree: int = field(default=0, metadata=_check(lambda v: 0 <= v <= MAX_DEGREE, f"0 (none) to {MAX_DEGREE}"))
    correction_box_m: tuple[float, ...] = field(
        default=(), metadata=_check(lambda b: len(b) in (0, 6) and all(b[2 * a] < b[2 * a + 1] for a in range(len(b) // 2)), "x0, x1, y0, y1, z0, z1 with each lower bound below its upper")
    )
    correction_x_m: tuple[float, ...] = field(default=(), metadata=_check(lambda c: all(abs(v) <= 1e-3 for v in c), "each coefficient within 1 mm"))
    correction_y_m: tuple[float, ...] = field(default=(), metadata=_check(lambda c: all(abs(v) <= 1e-3 for v in c), "each coefficient within 1 mm"))
    correction_z_m: tuple[float, ...] = field(default=(), metadata=_check(lambda c: all(abs(v) <= 1e-3 for v in c), "each coefficient within 1 mm"))
    source: str = ""  # how it was measured (written by ``ulaop calibrate``)

    def __post_init__(self):
        terms = n_terms(self.correction_degree) if self.correction_degree else 0
        if self.correction_degree and len(self.correction_box_m) != 6:
            raise ValueError(f"correction_box_m: 6 bounds (x0, x1, y0, y1, z0, z1) needed for correction_degree {self.correction_degree}")
        for name in ("correction_x_m", "correction_y_m", "correction_z_m"):
            if len(getattr(self, name)) != terms:
                raise ValueError(f"{name}: {terms} coefficients for correction_degree {self.correction_degree}, got {len(getattr(self, name))}")

    def apply(self, raw_m: np.ndarray) -> np.ndarray:
        """Positions from raw estimates [n, 3] (peak x, y; onset depth), before the echo
        delay (which needs the beamforming geometry: the localizer applies it)."""
        out = self._affine(raw_m)
        if self.correction_degree:
            coefficients = np.array([self.correction_x_m, self.correction_y_m, self.correction_z_m])
            out += monomials(normalised(out, self.correction_box_m), self.correction_degree) @ coefficients.T
        return out

    def _affine(self, raw_m: np.ndarray) -> np.ndarray:
        raw = np.asarray(raw_m, dtype=np.float64).reshape(-1, 3)
        out = raw * np.array([self.lateral_scale, self.lateral_scale, self.axial_scale])
        out[:, 2] += self.onset_offset_m
        return out


def n_terms(degree: int) -> int:
    """Monomials of total degree <= ``degree`` in three variables (the constant included)."""
    return (degree + 1) * (degree + 2) * (degree + 3) // 6


def _exponents(degree: int) -> list[tuple[int, int, int]]:
    return [e for d in range(degree + 1) for e in itertools.product(range(d + 1), repeat=3) if sum(e) == d]


def monomials(u: np.ndarray, degree: int) -> np.ndarray:
    """float64 [n, n_terms(degree)]: u_x^a u_y^b u_z^c for a + b + c <= degree, by degree,
    then lexicographically (the order of ``correction_*_m``)."""
    u = np.asarray(u, dtype=np.float64).reshape(-1, 3)
    return np.stack([np.prod(u ** np.array(e), axis=1) for e in _exponents(degree)], axis=1)


def normalised(pos_m: np.ndarray, box_m: tuple[float, ...]) -> np.ndarray:
    """Positions [n, 3] mapped from the box (x0, x1, y0, y1, z0, z1) to [-1, 1], clamped."""
    b = np.asarray(box_m, dtype=np.float64).reshape(3, 2)
    return np.clip((np.asarray(pos_m, dtype=np.float64) - b.mean(axis=1)) / (0.5 * (b[:, 1] - b[:, 0])), -1.0, 1.0)


RAW = Calibration()  # the localizer's raw estimates: what a phantom is measured with


@dataclass(frozen=True)
class Fit:
    calibration: Calibration
    residual_m: np.ndarray  # [n, 3] position - target after the fit
    targets: int
    loo_residual_m: np.ndarray | None = None  # [n, 3] each target's error from a fit without it (degree > 0)


class CalibrationRefused(ValueError):
    """The phantom's points cannot support the asked-for model."""


def fit_calibration(raw_m: np.ndarray, targets_m: np.ndarray, echo_delay_s: float = 0.0, source: str = "", degree: int = 0) -> Fit:
    """Least-squares calibration from raw estimates [n, 3] of known targets [n, 3].

    Depth: target z = axial_scale * raw z + onset_offset_m (needs two depths or more;
    with one, the scale stays 1). Lateral: target (x, y) = lateral_scale * raw (x, y),
    about the axis (needs a target off it; otherwise 1). ``degree`` > 0 then fits each
    axis's remaining error with a polynomial of that total degree over the targets'
    bounding box (:class:`Calibration`), which needs ``POINTS_PER_TERM`` targets per
    coefficient spread over all three axes (else :class:`CalibrationRefused`), and
    reports each target's leave-one-out error, which shows over-fitting.
    """
    raw, t = (np.asarray(a, dtype=np.float64).reshape(-1, 3) for a in (raw_m, targets_m))
    if len(raw) != len(t) or len(raw) == 0:
        raise ValueError(f"calibration: {len(raw)} estimates for {len(t)} targets")
    if not 0 <= degree <= MAX_DEGREE:
        raise CalibrationRefused(f"correction degree {degree}: 0 to {MAX_DEGREE}")
    cal = _fit_affine(raw, t, echo_delay_s, source)
    if degree == 0:
        return Fit(cal, cal.apply(raw) - t, len(raw))
    terms = n_terms(degree)
    if len(raw) < POINTS_PER_TERM * terms:
        raise CalibrationRefused(f"a degree-{degree} correction has {terms} coefficients per axis and needs >= {POINTS_PER_TERM * terms} phantom points, got {len(raw)}")
    cal = _fit_correction(cal, raw, t, degree)
    loo = np.empty_like(t)
    for i in range(len(t)):
        keep = np.arange(len(t)) != i
        loo[i] = _fit_correction(_fit_affine(raw[keep], t[keep], echo_delay_s, source), raw[keep], t[keep], degree, cal.correction_box_m).apply(raw[i])[0] - t[i]
    return Fit(cal, cal.apply(raw) - t, len(raw), loo)


def _fit_correction(cal: Calibration, raw: np.ndarray, t: np.ndarray, degree: int, box_m: tuple[float, ...] | None = None) -> Calibration:
    """``cal`` with a degree-``degree`` correction fitted to what its affine part leaves."""
    affine = cal.apply(raw)
    if box_m is None:
        lo, hi = t.min(axis=0), t.max(axis=0)
        if np.any(hi - lo < 1e-3):
            raise CalibrationRefused(
                f"a degree-{degree} correction needs phantom points spread over >= 1 mm along each axis; they span {', '.join(f'{a} {s * 1e3:.2f} mm' for a, s in zip('xyz', hi - lo))}"
            )
        box_m = tuple(float(v) for pair in zip(lo, hi) for v in pair)
    basis = monomials(normalised(affine, box_m), degree)
    if np.linalg.matrix_rank(basis, tol=1e-6 * np.linalg.norm(basis, 2)) < basis.shape[1]:
        raise CalibrationRefused(
            f"the phantom's {len(t)} points cannot determine a degree-{degree} correction (they lie on too few planes or lines); add points at other depths and lateral positions, or lower the degree"
        )
    coefficients = np.linalg.lstsq(basis, t - affine, rcond=None)[0]  # [terms, 3]
    as_tuple = lambda c: tuple(float(v) for v in c)  # noqa: E731
    return replace(
        cal, correction_degree=degree, correction_box_m=box_m, correction_x_m=as_tuple(coefficients[:, 0]), correction_y_m=as_tuple(coefficients[:, 1]), correction_z_m=as_tuple(coefficients[:, 2])
    )


def _fit_affine(raw: np.ndarray, t: np.ndarray, echo_delay_s: float, source: str) -> Calibration:
    if np.ptp(t[:, 2]) > 1e-3:
        a, o = np.linalg.lstsq(np.stack([raw[:, 2], np.ones(len(raw))], axis=1), t[:, 2], rcond=None)[0]
    else:
        a, o = 1.0, float(np.mean(t[:, 2] - raw[:, 2]))
    lateral = raw[:, :2].ravel()
    power = float(lateral @ lateral)
    s = float(lateral @ t[:, :2].ravel()) / power if power > (1e-3) ** 2 else 1.0
    return Calibration(onset_offset_m=float(o), axial_scale=float(a), lateral_scale=s, echo_delay_s=echo_delay_s, source=source)
