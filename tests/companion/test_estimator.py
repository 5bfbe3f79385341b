"""Velocity from mocap positions."""

import numpy as np
import pytest

from companion.estimator import VelocityEstimator


def test_constant_velocity_is_recovered_exactly():
    e = VelocityEstimator(window=0.1)
    for k in range(10):
        t = 0.01 * k
        e.update(t, np.array([1.0 + 0.5 * t, -2.0 * t, 1.2]))
    np.testing.assert_allclose(e.velocity(), [0.5, -2.0, 0.0], atol=1e-9)


def test_one_pose_gives_no_velocity():
    e = VelocityEstimator()
    e.update(0.0, np.zeros(3))
    assert e.velocity() is None


def test_old_and_nonfinite_poses_are_ignored():
    e = VelocityEstimator()
    e.update(1.0, np.array([0.0, 0.0, 0.0]))
    e.update(1.05, np.array([0.1, 0.0, 0.0]))
    e.update(1.02, np.array([9.0, 9.0, 9.0]))  # out of order
    e.update(1.06, np.array([np.nan, 0.0, 0.0]))
    np.testing.assert_allclose(e.velocity(), [2.0, 0.0, 0.0])


def test_noise_is_averaged_down_by_the_window():
    rng = np.random.default_rng(0)
    short, long = VelocityEstimator(window=0.011), VelocityEstimator(window=0.1)
    errs = {"short": [], "long": []}
    for k in range(2000):
        t = k * 0.005
        p = np.array([t, 0, 0]) + rng.normal(0, 0.0005, 3)
        short.update(t, p)
        long.update(t, p)
        if k > 50:
            errs["short"].append(short.velocity()[0] - 1)
            errs["long"].append(long.velocity()[0] - 1)
    assert np.std(errs["long"]) < 0.3 * np.std(errs["short"])


def test_window_must_be_positive():
    with pytest.raises(ValueError):
        VelocityEstimator(window=0)


def _circle(e: VelocityEstimator, w: float = 1.0, n: int = 100, dt: float = 0.02) -> np.ndarray:
    for k in range(n):
        t = k * dt
        e.update(t, np.array([np.cos(w * t), np.sin(w * t), 0.0]))
    t = (n - 1) * dt
    return np.array([-w * np.sin(w * t), w * np.cos(w * t), 0.0])


def test_the_slope_lags_by_half_its_window_on_a_circle():
    e = VelocityEstimator(window=0.15)
    truth = _circle(e)
    assert np.linalg.norm(e.velocity() - truth) == pytest.approx(0.075, rel=0.1)  # w * window / 2 * speed


def test_the_quadratic_fit_has_no_lag_on_a_circle():
    e = VelocityEstimator(window=0.15, fit="quadratic")
    truth = _circle(e)
    assert np.linalg.norm(e.velocity() - truth) < 0.005


def test_the_quadratic_fit_is_exact_under_constant_acceleration():
    e = VelocityEstimator(window=0.1, fit="quadratic")
    for k in range(20):
        t = 0.01 * k
        e.update(t, np.array([0.5 * 2.0 * t * t, 1.0 * t, 0.0]))
    np.testing.assert_allclose(e.velocity(), [2.0 * 0.19, 1.0, 0.0], atol=1e-9)


def test_the_quadratic_fit_needs_four_poses_and_uses_the_slope_before():
    e = VelocityEstimator(window=0.1, fit="quadratic")
    for k in range(3):
        e.update(0.01 * k, np.array([0.3 * 0.01 * k, 0.0, 0.0]))
    np.testing.assert_allclose(e.velocity(), [0.3, 0.0, 0.0], atol=1e-9)


def test_an_unknown_fit_is_refused_naming_it():
    with pytest.raises(ValueError, match="'cubic'"):
        VelocityEstimator(fit="cubic")
