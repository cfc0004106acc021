"""Background magnetometer calibration and hinge heading correction (docs/heading-aids.md)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ahrs_mocap.fusion import quaternion as quat
from ahrs_mocap.fusion.background_magcal import (
    STANDARD_GRAVITY,
    BackgroundMagCalibrator,
    BackgroundSettings,
    Quality,
    adoption_verdict,
    fit_hard_iron,
    heading_change_rad,
    quiet_up,
)
from ahrs_mocap.fusion.gyro_magcal import GyroIntegrator
from ahrs_mocap.fusion.hinge_heading import HingeHeadingEstimator, hinges_of
from ahrs_mocap.fusion.magcal import MagCalibration

FIELD_NWU = 47.0 * np.array([math.cos(math.radians(60)), 0.0, -math.sin(math.radians(60))])


def _trunk_samples(h: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A node that only yaws +-40 deg and tilts a few degrees: raw = R^T B + h."""
    yaw = np.radians(rng.uniform(-40, 40, 600))
    tilt = np.radians(rng.normal(0, 3, (600, 2)))
    q = quat.multiply(quat.yaw_quaternion(yaw),
                      quat.from_rotation_vector(np.column_stack([tilt, np.zeros(600)])))
    raw = quat.rotate_inverse(q, FIELD_NWU) + h + rng.normal(0, 0.2, (600, 3))
    up = quat.rotate_inverse(q, np.array([0.0, 0.0, 1.0]))
    return raw, up


def test_hard_iron_fit_recovers_the_offset_of_a_node_that_only_yaws() -> None:
    rng = np.random.default_rng(1)
    h = np.array([14.0, 20.0, 1.0])
    raw, up = _trunk_samples(h, rng)
    fit = fit_hard_iron(raw, up, strength_ut=47.0, vertical_ut=float(FIELD_NWU[2]))
    assert np.linalg.norm(fit.hard_iron - h) < 0.5
    assert fit.start == "hard_iron"
    assert MagCalibration.from_dict(fit.to_dict()).start == "hard_iron"


def test_adoption_never_replaces_a_good_fit_with_a_worse_or_narrower_one() -> None:
    settings = BackgroundSettings()
    good = Quality(norm_rms_percent=0.8, dip_rms_percent=1.0, score_percent=1.3,
                   coverage_percent=74.0)
    worse = Quality(norm_rms_percent=1.5, dip_rms_percent=1.0, score_percent=1.8,
                    coverage_percent=80.0)
    narrow = Quality(norm_rms_percent=0.4, dip_rms_percent=0.4, score_percent=0.6,
                     coverage_percent=30.0)
    assert adoption_verdict(worse, good, settings=settings) is None
    assert adoption_verdict(narrow, good, settings=settings) is None
    broken = Quality(norm_rms_percent=12.0, dip_rms_percent=5.0, score_percent=13.0,
                     coverage_percent=74.0)
    assert adoption_verdict(narrow, broken, settings=settings) is not None
    assert adoption_verdict(broken, None, settings=settings) is None


def test_heading_change_of_a_hard_iron_fit_undoes_the_offset_heading() -> None:
    h = np.array([10.0, -5.0, 3.0])
    q = quat.yaw_quaternion(0.3)
    raw = quat.rotate_inverse(q, FIELD_NWU) + h
    fit = MagCalibration(soft_iron=np.eye(3), hard_iron=h, offset_b=h, field_strength=47.0,
                         rms_error_percent=0.0, coverage_percent=10.0, iterations=0,
                         samples=1, start="hard_iron")
    # the filter, fooled by the raw field, reported this heading: field points north
    m_e = quat.rotate(q, raw)
    q_fooled = quat.multiply(quat.yaw_quaternion(-math.atan2(m_e[1], m_e[0])), q)
    delta = heading_change_rad(None, fit, raw, q_fooled)
    corrected = quat.multiply(quat.yaw_quaternion(delta), q_fooled)
    assert math.degrees(quat.angle_between(corrected, q)) < 1e-4


def _hinge(child: str):
    parents = {"right_thigh": None, "right_shank": "right_thigh",
               "right_upper_arm": None, "right_forearm": "right_upper_arm"}
    return next(s for s in hinges_of(parents) if s.child == child)


def test_one_axis_hinge_estimates_the_heading_offset_of_the_child() -> None:
    spec = _hinge("right_shank")
    estimator = HingeHeadingEstimator(spec)
    offset = math.radians(35.0)
    for k in range(400):
        t = k / 100
        q_thigh = quat.from_rotation_vector([0.0, 0.6 * math.sin(t), 0.0])
        knee = quat.from_rotation_vector([0.0, -1.0 * (1 + math.sin(2 * t)), 0.0])
        q_shank = quat.multiply(quat.yaw_quaternion(-offset), quat.multiply(q_thigh, knee))
        delta, confidence = estimator.update(q_thigh, q_shank, 0.01)
    assert abs(math.degrees(delta - offset)) < 0.1
    assert confidence > 0.5


def test_two_axis_elbow_estimates_the_heading_offset_while_it_flexes() -> None:
    spec = _hinge("right_forearm")
    estimator = HingeHeadingEstimator(spec)
    offset = math.radians(-20.0)
    for k in range(600):
        t = k / 100
        q_upper = quat.from_rotation_vector([0.8, 0.3 * math.sin(t), 0.0])
        elbow = quat.multiply(quat.from_rotation_vector([0.0, 1.2 * (1 + math.sin(3 * t)), 0.0]),
                              quat.from_rotation_vector([0.0, 0.0, 0.8 * math.sin(t)]))
        q_fore = quat.multiply(quat.yaw_quaternion(-offset), quat.multiply(q_upper, elbow))
        delta, confidence = estimator.update(q_upper, q_fore, 0.01)
    assert abs(math.degrees(delta - offset)) < 0.5
    assert confidence > 0.2


def test_the_hinge_estimate_solved_every_20_ms_is_the_every_call_estimate_held() -> None:
    """Every call updates the window; the solve runs when 20 ms of dt have gone by and
    gives what solving at every call gives then; between two solves the estimate holds."""
    for segment in ("right_forearm", "right_shank"):
        spec = _hinge(segment)
        held = HingeHeadingEstimator(spec)
        every = HingeHeadingEstimator(spec, solve_interval_s=0.0)
        offset = math.radians(25.0)
        solves = 0
        last = (0.0, 0.0)
        for k in range(960):  # 4 s at 240 poses a second
            t = k / 240
            q_upper = quat.from_rotation_vector([0.8, 0.3 * math.sin(t), 0.0])
            # flexion, and for the elbow pronation too (the knee has one axis)
            pronation = 0.8 * math.sin(t) if segment == "right_forearm" else 0.0
            joint = quat.multiply(
                quat.from_rotation_vector([0.0, 1.2 * (1 + math.sin(3 * t)), 0.0]),
                quat.from_rotation_vector([0.0, 0.0, pronation]))
            q_child = quat.multiply(quat.yaw_quaternion(-offset), quat.multiply(q_upper, joint))
            dt = 0.0 if k == 0 else 1 / 240
            exact = every.update(q_upper, q_child, dt)
            got = held.update(q_upper, q_child, dt)
            if k % 5 == 0:  # 5 / 240 s = 20.8 ms: the calls that solve
                assert got == pytest.approx(exact, abs=1e-12)
                solves += 1
            else:
                assert got == last
            last = got
        assert solves == 192
        assert abs(math.degrees(held.delta - offset)) < 0.5


def test_a_capture_is_turned_into_the_new_fits_earth_frame_whatever_the_filter_believed() -> None:
    from ahrs_mocap.fusion.capture_rebase import StillMoment, turned

    h = np.array([12.0, 20.0, -4.0])
    q_true = quat.multiply(quat.yaw_quaternion(0.8), quat.from_rotation_vector([0.1, -0.2, 0]))
    raw = quat.rotate_inverse(q_true, FIELD_NWU) + h
    fit = MagCalibration(soft_iron=np.eye(3), hard_iron=h, offset_b=h, field_strength=47.0,
                         rms_error_percent=0.0, coverage_percent=10.0, iterations=0,
                         samples=1, start="gyro")
    # the filter's heading at the capture, off by any amount (settled or not)
    for off in (-2.0, 0.3, 1.2):
        q_filter = quat.multiply(quat.yaw_quaternion(off), q_true)
        moment = turned(StillMoment(q_filter, raw), fit)
        assert math.degrees(quat.angle_between(moment.q_earth_sensor, q_true)) < 1e-4


def test_the_feed_on_floats_banks_what_the_array_formulas_give() -> None:
    # the calibrator's per-sample work runs on Python floats (scripts/bench_calibrator_feed.py):
    # each banked sample's up directions and gyroscope orientation are those of the
    # vectorised formulas, to rounding
    rng = np.random.default_rng(3)
    settings = BackgroundSettings()
    calibrator = BackgroundMagCalibrator(name="n", settings=settings)
    integrator = GyroIntegrator()
    fed: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # acc, gyr, q of each kept
    for i in range(400):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        quiet = i % 3 == 0
        acc = (quat.rotate_inverse(q, np.array([0.0, 0.0, 9.81])) + rng.normal(0, 0.02, 3)
               if quiet else rng.normal(0, 5, 3))
        gyr = rng.normal(0, 0.01 if quiet else 2.0, 3)
        mag = rng.normal(0, 40, 3)  # far from the last: every sample is kept
        calibrator.feed(0.01 * i, mag, acc, gyr, q_earth_sensor=q, fit_allowed=lambda: False)
        fed.append((acc, gyr, q))
        integrator.update(0.01 * i, gyr)
    raw, up = calibrator.bank()
    assert len(raw) == 400
    up_filter = np.array(calibrator._up_filter)
    for k, (acc, gyr, q) in enumerate(fed):
        norm = np.linalg.norm(acc)
        still = (abs(norm - STANDARD_GRAVITY) <= settings.quiet_acc_fraction * STANDARD_GRAVITY
                 and np.linalg.norm(gyr) <= settings.quiet_gyro_rad_s)
        if still:
            np.testing.assert_allclose(up[k], acc / norm, rtol=0, atol=1e-15)
        else:
            assert np.all(np.isnan(up[k]))
        np.testing.assert_allclose(up[k], quiet_up(acc, gyr, settings), rtol=0, atol=0)
        np.testing.assert_allclose(up_filter[k],
                                   quat.rotate_inverse(q, np.array([0.0, 0.0, 1.0])),
                                   rtol=0, atol=1e-15)
    assert np.count_nonzero(np.isfinite(up[:, 0])) > 50  # both kinds were fed
    np.testing.assert_array_equal(np.array(calibrator._q_gyro)[-1], integrator.q)
