"""The localizer's calibration: the fit against known offsets and scales, and `ulaop
calibrate` on a recorded point phantom whose pulse differs from the shipped calibration's
(two cycles instead of three), checked on other points of that pulse."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from acquisition.config import load_calibration, load_config, shipped_calibration
from acquisition.pipeline import Pipeline
from acquisition.report import pair
from acquisition.simulation import session_physics
from processing.calibration import Calibration, fit_calibration
from tests.nodes import free_endpoint, session_config, ulaop

# other points than the phantom's, 5 mm apart, inside its box
CHECK_POINTS = [(-1.5e-3, 0.5e-3, 12.5e-3), (2.0e-3, -1.0e-3, 16.0e-3), (-2.5e-3, 1.5e-3, 17.5e-3)]


def test_the_fit_recovers_a_known_offset_and_scales():
    rng = np.random.default_rng(3)
    targets = np.column_stack([rng.uniform(-4e-3, 4e-3, 9), rng.uniform(-3e-3, 3e-3, 9), rng.uniform(11e-3, 20e-3, 9)])
    truth = Calibration(onset_offset_m=4.6e-4, axial_scale=1.002, lateral_scale=0.997)
    raw = targets / np.array([truth.lateral_scale, truth.lateral_scale, truth.axial_scale])
    raw[:, 2] -= truth.onset_offset_m / truth.axial_scale
    fit = fit_calibration(raw, targets, echo_delay_s=1e-7)
    c = fit.calibration
    assert (c.onset_offset_m, c.axial_scale, c.lateral_scale, c.echo_delay_s) == pytest.approx((4.6e-4, 1.002, 0.997, 1e-7), rel=1e-9)
    assert np.abs(fit.residual_m).max() < 1e-12
    with pytest.raises(ValueError, match="2 estimates for 3 targets"):
        fit_calibration(raw[:2], targets[:3])


def points_error_um(cfg, calibration: Calibration) -> np.ndarray:
    """|error| [um] of CHECK_POINTS, rendered as linear points with cfg's pulse."""
    cfg = dataclasses.replace(cfg, sim=dataclasses.replace(cfg.sim, points_m=tuple(CHECK_POINTS), snr_db=30.0))
    pipeline = Pipeline(cfg)
    loc = pipeline.find_bubbles(pipeline.beamform(session_physics(cfg).render(0)), calibration)
    ei, ti, d = pair(loc[:, :3].astype(np.float64), np.asarray(CHECK_POINTS), 1e-3)
    assert sorted(ti) == [0, 1, 2], loc
    return d * 1e6


def test_a_phantom_recorded_with_another_pulse_calibrates_that_pulse(tmp_path, env, session):
    config = session_config(tmp_path, session, "phantom", edits={"pulse_cycles = 3": "pulse_cycles = 2", "volumes = 4": "volumes = 1"})
    rec, cal = tmp_path / "phantom.mcap", tmp_path / "cal.toml"
    p = ulaop("acquire", str(config), "--out", str(rec), "--listen", free_endpoint(), env=env)
    assert p.wait(timeout=180) == 0, p.stderr
    p = ulaop("calibrate", str(rec), "--out", str(cal), env=env)
    assert p.wait(timeout=180) == 0, p.stderr
    assert "5 of 5 targets in 1 volumes" in p.stdout
    calibration = load_calibration(cal)
    shipped = dataclasses.replace(shipped_calibration(), echo_delay_s=0.0)  # linear points: no agent
    # a shorter pulse: its onset lies nearer its centre, by about a third of 0.46 mm
    assert shipped.onset_offset_m - calibration.onset_offset_m > 100e-6
    two_cycles = load_config(config)
    assert np.all(points_error_um(two_cycles, calibration) < 10.0)  # as well as the default does its own pulse:
    three_cycles = load_config(session_config(tmp_path, session, "phantom", filename="three.toml"))
    assert np.all(points_error_um(three_cycles, shipped) < 10.0)
    assert np.all(points_error_um(two_cycles, shipped) > 50.0)  # and the shipped one would not do for it


def test_calibrate_says_what_is_wrong_with_its_input(tmp_path, env):
    targets = tmp_path / "targets.toml"
    targets.write_text("points_m = [[0.0, 0.0]]\n")
    rec = tmp_path / "none.mcap"
    p = ulaop("calibrate", str(rec), "--out", str(tmp_path / "cal.toml"), env=env)
    assert p.wait(timeout=60) != 0 and "no such file" in p.stderr
    rec.write_bytes(b"")
    p = ulaop("calibrate", str(rec), "--out", str(tmp_path / "cal.toml"), "--targets", str(targets), env=env)
    assert p.wait(timeout=60) != 0 and "points_m" in p.stderr and "[1, 2]" in p.stderr
    assert not (tmp_path / "cal.toml").exists()
    p = ulaop("process", "--session", "s", "--calibration", str(tmp_path / "cal.toml"), env=env)
    assert p.wait(timeout=60) == 2 and "offline only" in p.stderr
