"""Tests for sim_harness.plants: the paper's double integrator, the calibration helpers of the multirotor's
lag, and the re-export of the multirotor (its own tests: tests/companion/models/test_multirotor.py)."""

from __future__ import annotations

import numpy as np
import pytest

import companion.models.multirotor as models
from sim_harness import plants
from sim_harness.plants import DoubleIntegrator, MultirotorParams, velocity_lag_63, velocity_step_response


# -- double integrator -------------------------------------------------------


def test_double_integrator_matches_eq1_on_hand_computed_case():
    plant = DoubleIntegrator(T=0.5)
    p = np.array([[1.0, 2.0], [0.0, -1.0]])
    v = np.array([[3.0, -4.0], [0.0, 2.0]])
    u = np.array([[10.0, 0.5], [-2.0, 0.0]])
    p1, v1 = plant.step(p, v, u)
    # p(k+1) = p + T v ; v(k+1) = v + T u, worked by hand
    np.testing.assert_array_equal(p1, [[2.5, 0.0], [0.0, 0.0]])
    np.testing.assert_array_equal(v1, [[8.0, -3.75], [-1.0, 2.0]])
    # second step uses v(k+1), not v(k+2): p(k+2) = 2.5 + 0.5 * 8
    p2, v2 = plant.step(p1, v1, u)
    np.testing.assert_array_equal(p2, [[6.5, -1.875], [-0.5, 1.0]])
    np.testing.assert_array_equal(v2, [[13.0, -3.5], [-2.0, 2.0]])


def test_double_integrator_rejects_mismatched_shapes():
    with pytest.raises(ValueError):
        DoubleIntegrator(0.1).step(np.zeros((2, 2)), np.zeros((2, 3)), np.zeros((2, 2)))


# -- calibration helpers: the multirotor's lag -----------------------------------


def test_default_velocity_lag_63_is_about_0p7_s():
    lag = velocity_lag_63(MultirotorParams())
    assert 0.55 <= lag <= 0.85


def test_attitude_time_constant_adds_to_the_velocity_lag():
    fast = velocity_lag_63(MultirotorParams(attitude_time_constant=0.0))
    slow = velocity_lag_63(MultirotorParams(attitude_time_constant=0.5))
    assert slow > fast + 0.1


def test_step_response_starts_at_rest_and_settles_on_the_setpoint():
    # the I gain (MPC_XY_VEL_I_ACC = 0.4) removes the ~12 % overshoot only slowly
    t, v = velocity_step_response(MultirotorParams(), T=0.02, duration=10.0)
    assert t[0] == 0.0 and v[0] == 0.0
    assert t.shape == v.shape and t[-1] == pytest.approx(10.0)
    assert abs(v[-1] - 1.0) < 0.03


# -- re-export ------------------------------------------------------------------------


def test_plants_re_exports_the_multirotor_of_companion_models():
    assert plants.Multirotor is models.Multirotor
    assert plants.MultirotorParams is models.MultirotorParams
    assert plants.GRAVITY == models.GRAVITY
