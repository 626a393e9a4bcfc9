"""The localizer's calibration: the fit against known offsets and scales, and `ulaop
calibrate` on a recorded point phantom whose pulse differs from the shipped calibration's
(two cycles instead of three), checked on other points of that pulse."""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np
import pytest

from acquisition.config import load_calibration, load_config, shipped_calibration
from acquisition.session.pipeline import Pipeline
from acquisition.session.simulation import session_physics
from acquisition.tools.report import pair
from processing.calibration import Calibration, CalibrationRefused, fit_calibration
from tests.nodes import REPO, free_endpoint, session_config, session_name, ulaop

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


@pytest.fixture(scope="module")
def two_cycle_phantom(tmp_path_factory) -> tuple[Path, Path, dict]:
    """The shipped phantom with a two-cycle pulse, one volume, acquired once for this
    module: (its config, its recording, the nodes' environment)."""
    directory = tmp_path_factory.mktemp("two-cycle")
    env = {**os.environ, "ULAOP_CACHE": str(directory / "cache"), "PYTHONPATH": str(REPO)}
    config = session_config(directory, session_name("test_calibration::two_cycle_phantom"), "phantom", edits={"pulse_cycles = 3": "pulse_cycles = 2", "volumes = 4": "volumes = 1"})
    rec = directory / "phantom.mcap"
    p = ulaop("acquire", str(config), "--out", str(rec), "--listen", free_endpoint(), env=env)
    assert p.wait(timeout=180) == 0, p.stderr
    return config, rec, env


def test_a_phantom_recorded_with_another_pulse_calibrates_that_pulse(tmp_path, session, two_cycle_phantom):
    config, rec, env = two_cycle_phantom
    cal = tmp_path / "cal.toml"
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


def test_calibrate_refuses_a_correction_its_phantom_cannot_support(tmp_path, two_cycle_phantom):
    _, rec, env = two_cycle_phantom
    p = ulaop("calibrate", str(rec), "--out", str(tmp_path / "cal.toml"), "--degree", "2", env=env)
    assert p.wait(timeout=180) == 2
    assert "--degree" in p.stderr and "needs >= 20 phantom points, got 5" in p.stderr and "phantom.mcap" in p.stderr
    assert not (tmp_path / "cal.toml").exists()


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


def lattice_targets(n: int = 4) -> np.ndarray:
    axes = (np.linspace(-4e-3, 4e-3, n), np.linspace(-3e-3, 3e-3, n - 1), np.linspace(11e-3, 20e-3, n))
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)


def distortion_m(p: np.ndarray) -> np.ndarray:
    """A smooth position-dependent bias, up to ~25 um, of the kind one lateral scale cannot
    express: written by hand, in mm."""
    x, y, z = (p * 1e3).T
    return 1e-6 * np.stack([1.5 * x + 0.8 * x * (z - 15.0) - 0.6 * y * y, -2.0 * y + 0.5 * x * y + 0.4 * (z - 15.0) ** 2, 3.0 - 0.3 * x * x + 0.7 * y * (z - 15.0)], axis=1)


def test_a_position_dependent_correction_recovers_a_known_distortion_within_a_micrometre():
    truth = Calibration(onset_offset_m=4.6e-4, axial_scale=1.002, lateral_scale=0.997)
    targets = lattice_targets()  # 48 points, a lab's grid phantom
    positions = targets + distortion_m(targets)  # what an affine calibration alone would give
    raw = positions / np.array([truth.lateral_scale, truth.lateral_scale, truth.axial_scale])
    raw[:, 2] -= truth.onset_offset_m / truth.axial_scale
    plain = fit_calibration(raw, targets)
    assert np.abs(plain.residual_m).max() > 8e-6  # offset and scales cannot express it
    fit = fit_calibration(raw, targets, degree=2)
    assert fit.calibration.correction_degree == 2 and len(fit.calibration.correction_x_m) == 10
    assert np.abs(fit.residual_m).max() < 1e-6
    assert np.abs(fit.loo_residual_m).max() < 1e-6  # exact model: leaving a point out changes nothing
    # between the phantom's points too
    rng = np.random.default_rng(24)
    others = np.column_stack([rng.uniform(-3.5e-3, 3.5e-3, 50), rng.uniform(-2.5e-3, 2.5e-3, 50), rng.uniform(11.5e-3, 19.5e-3, 50)])
    seen = others + distortion_m(others)
    raw_others = seen / np.array([truth.lateral_scale, truth.lateral_scale, truth.axial_scale])
    raw_others[:, 2] -= truth.onset_offset_m / truth.axial_scale
    assert np.abs(fit.calibration.apply(raw_others) - others).max() < 1e-6


def test_leave_one_out_shows_a_correction_that_fits_noise():
    rng = np.random.default_rng(5)
    targets = lattice_targets()[rng.choice(48, 22, replace=False)]  # 22 of a grid phantom's points: just enough for degree 2
    raw = targets + rng.normal(0.0, 3e-6, targets.shape)  # no distortion, 3 um noise
    fit = fit_calibration(raw, targets, degree=2)
    fitted, left_out = (np.sqrt(np.mean(r**2)) for r in (fit.residual_m, fit.loo_residual_m))
    assert left_out > 1.5 * fitted  # the fit's own residual flatters it; leave-one-out does not


def test_a_phantom_that_cannot_support_the_correction_is_refused():
    targets = lattice_targets()
    with pytest.raises(CalibrationRefused, match=r"needs >= 20 phantom points, got 5"):
        fit_calibration(targets[:5], targets[:5], degree=2)
    flat = targets[np.isclose(targets[:, 2], targets[0, 2])]  # one depth only: 12 points
    with pytest.raises(CalibrationRefused, match=r"spread over >= 1 mm along each axis.*z 0.00 mm"):
        fit_calibration(np.concatenate([flat, flat]), np.concatenate([flat, flat]), degree=1)
    two_depths = targets[targets[:, 2] < 15e-3]  # 24 points on two planes: no z^2 term
    with pytest.raises(CalibrationRefused, match="lie on too few planes"):
        fit_calibration(two_depths, two_depths, degree=2)
    with pytest.raises(CalibrationRefused, match="0 to 3"):
        fit_calibration(targets, targets, degree=4)


def test_a_calibration_file_with_a_correction_round_trips_and_a_wrong_one_names_its_key(tmp_path):
    from acquisition.config import ConfigError
    from acquisition.tools.calibrate import calibration_toml

    targets = lattice_targets()
    raw = targets - distortion_m(targets)
    fit = fit_calibration(raw, targets, degree=2)
    path = tmp_path / "cal.toml"
    path.write_text(calibration_toml(fit, "test"))
    loaded = load_calibration(path)
    assert np.abs(loaded.apply(raw) - fit.calibration.apply(raw)).max() < 1e-8  # the file rounds the scales to 1e-6
    path.write_text(path.read_text().replace("correction_degree = 2", "correction_degree = 1"))
    with pytest.raises(ConfigError, match=r"correction_x_m.*4 coefficients for correction_degree 1, got 10"):
        load_calibration(path)
