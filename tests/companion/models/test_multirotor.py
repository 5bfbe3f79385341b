"""Tests for companion.models.multirotor: the PX4-like multirotor, its parameters and its linearisation."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pydantic import ValidationError

from companion.models.multirotor import GRAVITY, Multirotor, MultirotorParams, linear_axis

QUIET = dict(mocap_noise_std=0.0, velocity_noise_std=0.0)


# -- control law ---------------------------------------------------


def test_zero_lag_and_huge_p_gain_converge_to_velocity_setpoint():
    params = MultirotorParams(
        attitude_time_constant=0.0, vel_p_acc=50.0, vel_i_acc=0.0, vel_d_acc=0.0,
        z_vel_p_acc=50.0, z_vel_i_acc=0.0, **QUIET,
    )
    plant = Multirotor(params, T=0.02, n_agents=3, dim=3)
    plant.reset(np.zeros((3, 3)), np.zeros((3, 3)))
    v_sp = np.array([[0.5, -0.3, 0.2], [-1.0, 2.0, -0.4], [0.0, 0.0, 1.0]])
    for _ in range(50):  # 1 s
        plant.step(v_sp)
    np.testing.assert_allclose(plant.v, v_sp, atol=1e-6)


def test_drag_leaves_the_velocity_short_of_the_setpoint_without_the_integral():
    # dv/dt = P (v_sp - v) - drag v settles at v = P / (P + drag) v_sp: SIH's 1 N/(m/s) on 1 kg with PX4's P = 1.8
    params = MultirotorParams(drag=1.0, vel_i_acc=0.0, **QUIET)
    plant = Multirotor(params, T=0.05, n_agents=1, dim=2)
    plant.reset(np.zeros((1, 2)), np.zeros((1, 2)))
    for _ in range(200):
        plant.step(np.array([[1.0, -0.5]]))
    np.testing.assert_allclose(plant.v[0], np.array([1.0, -0.5]) * 1.8 / 2.8, rtol=1e-3)


def test_drag_is_paid_by_its_feed_forward():
    params = MultirotorParams(drag=1.0, vel_i_acc=0.0, **QUIET)
    plant = Multirotor(params, T=0.05, n_agents=1, dim=2)
    v = np.array([[0.8, 0.3]])
    plant.reset(np.zeros((1, 2)), v)
    for _ in range(100):
        plant.step(v, 1.0 * v)
    np.testing.assert_allclose(plant.v, v, atol=1e-3)


def test_the_integrator_can_start_where_it_balances_the_drag():
    params = MultirotorParams(drag=1.0, **QUIET)
    v = np.array([[0.5, 0.0]])

    def after_2s(balanced: bool) -> np.ndarray:
        plant = Multirotor(params, T=0.05, n_agents=1, dim=2)
        plant.reset(np.zeros((1, 2)), v)
        if balanced:
            plant.set_integrator(1.0 * v)
        for _ in range(40):
            plant.step(v)
        return plant.v

    np.testing.assert_allclose(after_2s(True), v, atol=0.01)  # the attitude lag's start at rest costs ~1 %
    assert np.abs(after_2s(False) - v).max() > 0.1  # from zero it first slows to P / (P + drag) of v_sp
    with pytest.raises(ValueError, match="integrator must have shape"):
        Multirotor(params, T=0.05).set_integrator(np.zeros(2))


def test_acceleration_feedforward_tracks_a_ramp_better():
    alpha, T, k = 1.0, 0.02, 100  # 1 m/s^2 ramp for 2 s

    def worst_error(feedforward: bool) -> float:
        plant = Multirotor(MultirotorParams(**QUIET), T=T, n_agents=1, dim=2)
        err = 0.0
        for i in range(k):
            v_sp = np.array([[alpha * i * T, 0.0]])
            a_ff = np.array([[alpha, 0.0]]) if feedforward else None
            plant.step(v_sp, a_ff)
            err = max(err, abs(plant.v[0, 0] - alpha * (i + 1) * T))
        return err

    with_ff, without_ff = worst_error(True), worst_error(False)
    assert with_ff < 0.5 * without_ff


def test_tilt_limit_clamps_lateral_acceleration():
    params = MultirotorParams(tilt_max_deg=30.0, attitude_time_constant=0.0, **QUIET)
    plant = Multirotor(params, T=0.02, n_agents=2, dim=2)
    v_sp = np.array([[10.0, 0.0], [-6.0, 8.0]])  # huge error -> saturated demand
    peak = 0.0
    for _ in range(25):
        plant.step(v_sp)
        peak = max(peak, float(np.linalg.norm(plant.a, axis=1).max()))
    limit = GRAVITY * math.tan(math.radians(30.0))
    assert peak <= limit * (1 + 1e-9)
    assert peak > 0.99 * limit  # the demand really was clamped, not just small


def test_optional_acc_hor_max_clamps_below_the_tilt_limit():
    params = MultirotorParams(acc_hor_max=3.0, attitude_time_constant=0.0, **QUIET)
    plant = Multirotor(params, T=0.02, n_agents=1, dim=2)
    peak = 0.0
    for _ in range(25):
        plant.step(np.array([[10.0, 0.0]]))
        peak = max(peak, float(np.linalg.norm(plant.a, axis=1).max()))
    assert 2.99 < peak <= 3.0 + 1e-9


def test_vertical_velocity_is_limited_to_px4_climb_and_descent_rates():
    params = MultirotorParams(**QUIET)
    plant = Multirotor(params, T=0.02, n_agents=2, dim=3)
    v_sp = np.array([[0.0, 0.0, 10.0], [0.0, 0.0, -10.0]])  # axis 2 points up
    for _ in range(300):  # 6 s
        plant.step(v_sp)
    np.testing.assert_allclose(plant.v[:, 2], [params.z_vel_max_up, -params.z_vel_max_dn], atol=0.02)
    assert plant.p[0, 2] > 0 > plant.p[1, 2]


def test_two_d_plant_holds_no_vertical_state():
    plant = Multirotor(MultirotorParams(**QUIET), T=0.02, n_agents=4, dim=2)
    plant.step(np.ones((4, 2)), np.ones((4, 2)))
    assert plant.p.shape == plant.v.shape == plant.a.shape == (4, 2)


# -- measurement ----------------------------------------------------


def _climbing_plant(latency: float, T: float, substeps: int) -> Multirotor:
    params = MultirotorParams(mocap_latency=latency, substeps=substeps, **QUIET)
    return Multirotor(params, T=T, n_agents=2, dim=3)


def test_measure_returns_the_state_one_latency_ago_at_period_boundaries():
    T = 0.02
    plant = _climbing_plant(latency=T, T=T, substeps=10)
    v_sp = np.array([[1.0, -0.5, 0.3], [0.0, 2.0, -0.2]])
    previous = (plant.p, plant.v)
    for _ in range(20):
        plant.step(v_sp)
        p_meas, v_meas = plant.measure()
        np.testing.assert_allclose(p_meas, previous[0], rtol=0, atol=1e-12)
        np.testing.assert_allclose(v_meas, previous[1], rtol=0, atol=1e-12)
        assert not np.allclose(v_meas, plant.v)  # the delay is visible
        previous = (plant.p, plant.v)


def test_measure_latency_resolves_fine_steps_inside_a_period():
    # A: T = 20 ms in 10 fine steps, latency 10 ms. B: same fine step, T = 10 ms, no latency.
    # With a constant setpoint both run identical fine steps, so A's measurement after
    # k periods is B's state after 2k - 1 periods.
    a = _climbing_plant(latency=0.01, T=0.02, substeps=10)
    b = _climbing_plant(latency=0.0, T=0.01, substeps=5)
    v_sp = np.array([[1.0, -0.5, 0.3], [0.0, 2.0, -0.2]])
    b.step(v_sp)
    for _ in range(10):
        a.step(v_sp)
        p_meas, v_meas = a.measure()
        np.testing.assert_allclose(p_meas, b.p, rtol=0, atol=1e-12)
        np.testing.assert_allclose(v_meas, b.v, rtol=0, atol=1e-12)
        b.step(v_sp)
        b.step(v_sp)


def test_measurement_noise_has_the_configured_std():
    params = MultirotorParams(mocap_latency=0.0)
    plant = Multirotor(params, T=0.02, n_agents=4000, dim=3)
    p_meas, v_meas = plant.measure(np.random.default_rng(1234))
    p_err, v_err = p_meas - plant.p, v_meas - plant.v
    assert abs(p_err.std() / params.mocap_noise_std - 1) < 0.05
    assert abs(v_err.std() / params.velocity_noise_std - 1) < 0.05
    assert abs(p_err.mean()) < 5 * params.mocap_noise_std / math.sqrt(p_err.size)


def test_measure_without_rng_refuses_when_noise_is_enabled():
    with pytest.raises(ValueError):
        Multirotor(MultirotorParams(), T=0.02).measure(None)


# -- parameters ------------------------------------------------------------------


def test_multirotor_params_reject_extra_keys():
    with pytest.raises(ValidationError):
        MultirotorParams(vel_p_acc=1.8, not_a_px4_param=1.0)
    with pytest.raises(ValidationError):
        MultirotorParams.model_validate({"MPC_XY_VEL_P_ACC": 1.8})


def test_defaults_are_stock_px4_v1_16_values():
    p = MultirotorParams()
    assert (p.vel_p_acc, p.vel_i_acc, p.vel_d_acc) == (1.8, 0.4, 0.2)
    assert (p.z_vel_p_acc, p.z_vel_i_acc, p.z_vel_d_acc) == (4.0, 2.0, 0.0)
    assert (p.tilt_max_deg, p.vel_max, p.acc_hor_max) == (45.0, 12.0, None)
    assert (p.mocap_noise_std, p.mocap_latency) == (0.0005, 0.005)
    assert p.acc_hor_limit == pytest.approx(GRAVITY)


def test_every_parameter_has_a_description():
    for name, field in MultirotorParams.model_fields.items():
        assert field.description, name


# -- linearisation ----------------------------------------------------------------


def _gentle_inputs(rng, k):
    """Setpoints that keep every limit inactive: |v_sp| < 1 m/s, |a_ff| < 1 m/s^2."""
    return rng.uniform(-1, 1, size=(k, 2)), rng.uniform(-1, 1, size=(k, 2))


@pytest.mark.parametrize("params", [
    MultirotorParams(**QUIET),
    MultirotorParams(attitude_time_constant=0.0, **QUIET),
    MultirotorParams(veld_lp=0.0, vel_i_acc=0.0, **QUIET),
    MultirotorParams(vel_p_acc=0.6, vel_d_acc=0.8, attitude_time_constant=0.05, substeps=7, **QUIET),
    MultirotorParams(drag=1.0, attitude_time_constant=0.1, **QUIET),
    MultirotorParams(drag=0.7, attitude_time_constant=0.0, **QUIET),
], ids=["stock", "no lag", "raw derivative, no I", "fitted-like", "SIH drag", "drag, no lag"])
def test_period_matrices_reproduce_multirotor_step_while_no_limit_is_active(params):
    T, k = 0.05, 200
    plant = Multirotor(params, T=T, n_agents=1, dim=2)
    p0, v0 = np.array([[0.3, -0.2]]), np.array([[0.4, 0.1]])
    plant.reset(p0, v0)
    A, B = linear_axis(params, T).period()
    x = np.array([[p0[0, a], v0[0, a], 0.0, 0.0, 0.0, v0[0, a]] for a in range(2)]).T  # (6, axes)
    v_sp, a_ff = _gentle_inputs(np.random.default_rng(5), k)
    for i in range(k):
        plant.step(v_sp[i][None], a_ff[i][None])
        x = A @ x + B @ np.stack([v_sp[i], a_ff[i]])
        for row, got in enumerate((plant.p, plant.v, plant.a, plant.integrator)):
            np.testing.assert_allclose(x[row], got[0], rtol=0, atol=1e-9)


@pytest.mark.parametrize("latency", [0.0, 0.005, 0.0123, 0.07])
def test_measurement_taps_reproduce_measure(latency):
    T = 0.05
    params = MultirotorParams(mocap_latency=latency, **QUIET)
    plant = Multirotor(params, T=T, n_agents=1, dim=2)
    lin = linear_axis(params, T)
    fine = [np.zeros(6)]  # x after each fine step, axis 0 (the vehicle starts at rest at 0)
    v_sp, a_ff = _gentle_inputs(np.random.default_rng(6), 40)
    for i in range(40):
        plant.step(v_sp[i][None], a_ff[i][None])
        w = np.array([v_sp[i, 0], a_ff[i, 0]])
        for _ in range(lin.substeps):
            fine.append(lin.F @ fine[-1] + lin.G @ w)
        expected = sum(wt * fine[max(len(fine) - 1 - m, 0)][:2] for m, wt in lin.taps)
        p_meas, v_meas = plant.measure()
        np.testing.assert_allclose([p_meas[0, 0], v_meas[0, 0]], expected, rtol=0, atol=1e-12)


def test_zero_integral_gain_holds_the_linear_integrator_at_zero():
    lin = linear_axis(MultirotorParams(vel_i_acc=0.0), T=0.05)
    A, _ = lin.period()
    assert np.all(A[3] == 0.0)  # no free integrator: the vehicle's integral stays at its reset value, 0
