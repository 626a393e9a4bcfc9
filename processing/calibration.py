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
  by it.

Positions are in m in the probe frame (SPEC section 1), float64 [n, 3].
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


def _check(rule, why: str) -> dict:
    return {"check": rule, "why": why}


@dataclass(frozen=True)
class Calibration:
    onset_offset_m: float = field(default=0.0, metadata=_check(lambda v: -2e-3 <= v <= 2e-3, "within 2 mm"))
    axial_scale: float = field(default=1.0, metadata=_check(lambda v: 0.8 <= v <= 1.25, "within 20 %"))
    lateral_scale: float = field(default=1.0, metadata=_check(lambda v: 0.8 <= v <= 1.25, "within 20 %"))
    echo_delay_s: float = field(default=0.0, metadata=_check(lambda v: -1e-6 <= v <= 1e-6, "within 1 us"))
    source: str = ""  # how it was measured (written by ``ulaop calibrate``)

    def apply(self, raw_m: np.ndarray) -> np.ndarray:
        """Positions from raw estimates [n, 3] (peak x, y; onset depth), before the echo
        delay (which needs the beamforming geometry: the localizer applies it)."""
        raw = np.asarray(raw_m, dtype=np.float64).reshape(-1, 3)
        out = raw * np.array([self.lateral_scale, self.lateral_scale, self.axial_scale])
        out[:, 2] += self.onset_offset_m
        return out


RAW = Calibration()  # the localizer's raw estimates: what a phantom is measured with


@dataclass(frozen=True)
class Fit:
    calibration: Calibration
    residual_m: np.ndarray  # [n, 3] position - target after the fit
    targets: int


def fit_calibration(raw_m: np.ndarray, targets_m: np.ndarray, echo_delay_s: float = 0.0, source: str = "") -> Fit:
    """Least-squares calibration from raw estimates [n, 3] of known targets [n, 3].

    Depth: target z = axial_scale * raw z + onset_offset_m (needs two depths or more;
    with one, the scale stays 1). Lateral: target (x, y) = lateral_scale * raw (x, y),
    about the axis (needs a target off it; otherwise 1).
    """
    raw, t = (np.asarray(a, dtype=np.float64).reshape(-1, 3) for a in (raw_m, targets_m))
    if len(raw) != len(t) or len(raw) == 0:
        raise ValueError(f"calibration: {len(raw)} estimates for {len(t)} targets")
    if np.ptp(t[:, 2]) > 1e-3:
        a, o = np.linalg.lstsq(np.stack([raw[:, 2], np.ones(len(raw))], axis=1), t[:, 2], rcond=None)[0]
    else:
        a, o = 1.0, float(np.mean(t[:, 2] - raw[:, 2]))
    lateral = raw[:, :2].ravel()
    power = float(lateral @ lateral)
    s = float(lateral @ t[:, :2].ravel()) / power if power > (1e-3) ** 2 else 1.0
    cal = Calibration(onset_offset_m=float(o), axial_scale=float(a), lateral_scale=s, echo_delay_s=echo_delay_s, source=source)
    return Fit(cal, cal.apply(raw) - t, len(raw))
