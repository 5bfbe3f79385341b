"""companion.core.reference: the lag-aware tracking law (R1)-(R3)."""

import numpy as np
import pytest

from companion.core.reference import Tracking, anchor, formation_jerk, reference_step, tracking_setpoint


def test_reference_step_is_the_double_integrator_of_model_1():
    p, v = reference_step(np.array([1.0, 2.0]), np.array([0.5, -1.0]), np.array([2.0, 4.0]), 0.05)
    assert p == pytest.approx([1.025, 1.95])
    assert v == pytest.approx([0.6, -0.8])


def test_anchor_leaves_a_reference_within_the_radius_alone():
    p_r, v_r, pulled = anchor(np.array([[0.1, 0.0]]), np.array([[0.0, 0.2]]), np.zeros((1, 2)), np.zeros((1, 2)), 0.5)
    assert p_r[0] == pytest.approx([0.1, 0.0]) and v_r[0] == pytest.approx([0.0, 0.2])
    assert not pulled.any()


def test_anchor_pulls_a_runaway_reference_back_to_the_radius():
    p_r, v_r, pulled = anchor(np.array([[3.0, 4.0]]), np.array([[0.0, 0.0]]), np.zeros((1, 2)), np.zeros((1, 2)), 0.5)
    assert np.linalg.norm(p_r) == pytest.approx(0.5)
    assert p_r[0] == pytest.approx([0.3, 0.4])  # along the gap
    assert pulled.all()


def test_anchor_bounds_the_velocity_gap_too():
    _, v_r, pulled = anchor(np.zeros(2), np.array([0.0, 2.0]), np.zeros(2), np.array([0.0, 0.5]), 0.5)
    assert v_r == pytest.approx([0.0, 1.0])
    assert bool(pulled)


def test_tracking_setpoint_on_the_reference_is_the_feed_forward_alone():
    tr = Tracking(kp=1.5, ki=0.3, ff=1.2, jerk=0.25)
    j = np.array([0.0, -0.125])
    v_sp, a_ff, integral = tracking_setpoint(np.array([1.0, 0.0]), np.array([0.0, 0.5]), np.array([-0.25, 0.0]),
                                             j, np.array([1.0, 0.0]), np.zeros(2), 0.05, tr)
    assert v_sp == pytest.approx([0.0, 0.5])
    # u is the acceleration at t_k + T: taken back to the middle of the hold, u - (T/2) j
    assert a_ff == pytest.approx(1.2 * (np.array([-0.25, 0.0]) - 0.025 * j) + 0.25 * j)
    assert integral == pytest.approx([0.0, 0.0])


def _circle_samples(w, T, k):
    """p_r, v_r, u of model (1) on the exact-sampled unit circle at sample k, and h_ia(k-1), h_ia(k+1)."""
    p = lambda q: np.array([np.cos(w * q * T), np.sin(w * q * T)])  # noqa: E731
    v = lambda q: (p(q + 1) - p(q)) / T  # noqa: E731
    u = lambda q: (v(q + 1) - v(q)) / T  # noqa: E731
    return p(k), v(k), u(k), u(k - 1), u(k + 1)


def test_formation_jerk_is_the_jerk_at_the_middle_of_the_hold_led_by_the_shift():
    w, T, s, k = 2.0, 0.05, 0.0125, 7
    _, _, u, u_prev, u_next = _circle_samples(w, T, k)
    t = k * T + T / 2 + s
    exact = w ** 3 * np.array([np.sin(w * t), -np.cos(w * t)])
    assert np.abs(formation_jerk(u_prev, u, u_next, T, s) - exact).max() < 0.01 * w ** 3


def test_feed_forward_inverts_the_vehicle_at_the_middle_of_the_hold():
    # the setpoints are held over [t_k, t_k + T): each term must be the exact inversion at t_k + T/2 + s
    w, T, s, k = 2.0, 0.05, 0.0125, 7
    ff, tau, drag = 1.2, 0.28, 1.0
    p_r, v_r, u, u_prev, u_next = _circle_samples(w, T, k)
    tr = Tracking(kp=0.0, ki=0.0, shift=s, ff=ff, jerk=tau, drag=drag)
    v_sp, a_ff, _ = tracking_setpoint(p_r, v_r, u, formation_jerk(u_prev, u, u_next, T, s), p_r, np.zeros(2), T, tr)
    t = k * T + T / 2 + s
    qd = w * np.array([-np.sin(w * t), np.cos(w * t)])
    qdd = -w * w * np.array([np.cos(w * t), np.sin(w * t)])
    need = ff * qdd + tau * (-w * w * qd) + drag * (qd + tau * qdd)
    assert np.abs(v_sp - qd).max() < 1e-3
    assert np.abs(a_ff - need).max() < 0.02  # the hold-start law (u, and the jerk at t_k + 3T/2) was 0.22 off


def test_tracking_setpoint_steers_back_to_the_reference():
    tr = Tracking(kp=2.0, ki=0.0)
    v_sp, _, _ = tracking_setpoint(np.zeros(2), np.zeros(2), np.zeros(2), np.zeros(2), np.array([0.1, -0.2]),
                                   np.zeros(2), 0.05, tr)
    assert v_sp == pytest.approx([-0.2, 0.4])


def test_tracking_integral_is_bounded_by_i_max():
    tr = Tracking(kp=0.0, ki=0.5, i_max=0.3)
    integral = np.zeros(2)
    for _ in range(1000):
        v_sp, _, integral = tracking_setpoint(np.array([1.0, 0.0]), np.zeros(2), np.zeros(2), np.zeros(2),
                                              np.zeros(2), integral, 0.05, tr)
    assert v_sp == pytest.approx([0.3, 0.0])


def test_kv_adds_the_velocity_error_at_the_instant_the_position_error_is_taken():
    tr = Tracking(kp=0.0, ki=0.0, kv=0.5, shift=0.1, ff=1.0, jerk=0.0)
    v_r, u, v = np.array([1.0, 0.0]), np.array([0.0, 2.0]), np.array([0.8, 0.3])
    v_sp, _, _ = tracking_setpoint(np.zeros(2), v_r, u, np.zeros(2), np.zeros(2), np.zeros(2), 0.05, tr, v)
    # v_r is the velocity at t_k + T/2; at t_k + shift it is v_r + (0.1 - 0.025) u = [1.0, 0.15]
    base, _, _ = tracking_setpoint(np.zeros(2), v_r, u, np.zeros(2), np.zeros(2), np.zeros(2), 0.05, tr)
    assert v_sp - base == pytest.approx(0.5 * (np.array([1.0, 0.15]) - v))


def test_shift_tracks_the_reference_ahead_in_time():
    tr = Tracking(kp=1.0, ki=0.0, shift=0.1, ff=1.0, jerk=0.0)
    v_sp, _, _ = tracking_setpoint(np.zeros(2), np.array([1.0, 0.0]), np.array([0.0, 2.0]), np.zeros(2),
                                   np.zeros(2), np.zeros(2), 0.05, tr)
    # the smooth path through p_r = 0 with velocity v_r at t_k + T/2 has velocity v_r - (T/2) u = [1, -0.05]
    # at t_k; 0.1 s on it is at [0.1, -0.005 + 0.01]. v_sp = v_r + shift u + kp (that point - p)
    assert v_sp == pytest.approx([1.0 + 0.1, 0.2 + 0.005])


def test_for_vehicle_inverts_the_velocity_d_term_and_the_attitude_lag():
    tr = Tracking.for_vehicle(vel_d_acc=0.58, attitude_time_constant=0.15, kp=1.0)
    assert (tr.ff, tr.jerk, tr.kp) == pytest.approx((1.58, 0.15, 1.0))


def test_drag_feed_forward_pays_the_drag_at_the_velocity_led_by_shift_and_lag():
    tr = Tracking(kp=1.0, ki=0.0, shift=0.1, ff=1.0, jerk=0.2, drag=0.9)
    v_r, u = np.array([1.0, -0.5]), np.array([0.0, 2.0])
    _, a_ff, _ = tracking_setpoint(np.zeros(2), v_r, u, np.zeros(2), np.zeros(2), np.zeros(2), 0.05, tr)
    _, a_nodrag, _ = tracking_setpoint(np.zeros(2), v_r, u, np.zeros(2), np.zeros(2), np.zeros(2), 0.05,
                                       Tracking(kp=1.0, ki=0.0, shift=0.1, ff=1.0, jerk=0.2))
    # u (j = 0) is the acceleration at every time: the drag at v_r led by shift and lag
    assert a_ff - a_nodrag == pytest.approx(0.9 * (v_r + (0.1 + 0.2) * u))


def test_for_vehicle_carries_the_airframes_drag():
    assert Tracking.for_vehicle(vel_d_acc=0.2, attitude_time_constant=0.1, drag=0.99).drag == 0.99
