"""companion.models.autopilot: the emulated PX4 autopilot the sim vehicle and the PX4 stand-in share."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.models import autopilot as ap
from companion.models.multirotor import GRAVITY, Multirotor, MultirotorParams

PRM = ap.PX4_DEFAULTS


def _hover(kind: str = "ideal", T: float = 0.01, z: float = -1.0) -> ap.Body:
    b = ap.Body(kind, T)
    b.reset([0.0, 0.0, z], np.zeros(3))
    return b


# ---------------------------------------------------------------- the body


def test_the_ideal_body_follows_the_feed_forward_as_a_double_integrator():
    b = _hover(T=0.05)
    u = np.array([0.4, -0.2, 0.0])
    v = np.zeros(3)
    for _ in range(20):  # protocol (5)'s setpoint: v_sp = v + T u, a_ff = u
        b.step(v + 0.05 * u, u)
        v = b.v
    # P (v_sp - v) adds 1.8 * 0.05 = 9 % of u on top of the feed-forward
    assert b.v[:2] == pytest.approx(1.0 * u[:2] * 1.09, rel=0.02)
    assert b.p[:2] == pytest.approx(0.5 * u[:2] * 1.09, rel=0.05)


def test_the_ideal_body_holds_a_stale_setpoint_instead_of_drifting_off_it():
    b = _hover()
    b.reset([0.0, 0.0, -1.0], [0.0, 0.0, 0.3])  # sinking when the setpoint went stale
    for _ in range(500):
        b.step(np.zeros(3), np.zeros(3))  # a held zero setpoint with a zero feed-forward, 5 s
    assert np.abs(b.v).max() < 1e-3
    assert b.p[2] == pytest.approx(-1.0 + 0.3 / 4.0, abs=0.01)  # stopped after v/P of sinking (MPC_Z_VEL_P_ACC 4)


def test_the_ideal_body_reaches_a_velocity_setpoint_at_the_velocity_loop_gain():
    b = _hover()
    for _ in range(100):  # 1 s
        b.step(np.array([1.0, 0.0, 0.0]))
    assert b.v[0] == pytest.approx(1.0 - math.exp(-1.8), abs=0.02)  # MPC_XY_VEL_P_ACC = 1.8


def test_the_ideal_body_limits_its_velocity_setpoint_as_px4():
    b = _hover()
    for _ in range(1000):
        b.step(np.array([30.0, 0.0, -10.0]))
    assert b.v[0] == pytest.approx(12.0, abs=0.01)  # MPC_XY_VEL_MAX
    assert b.v[2] == pytest.approx(-3.0, abs=0.01)  # MPC_Z_VEL_MAX_UP


def test_the_realistic_body_is_the_multirotor_in_ned():
    b = _hover("realistic")
    mr = Multirotor(MultirotorParams(), T=0.01, n_agents=1, dim=3)
    mr.reset(np.array([[0.0, 0.0, 1.0]]), np.zeros((1, 3)))
    for _ in range(50):
        b.step(np.array([0.5, 0.2, -0.3]), np.array([0.1, 0.0, 0.0]))
        mr.step(np.array([[0.5, 0.2, 0.3]]), np.array([[0.1, 0.0, 0.0]]))
    assert b.p == pytest.approx(mr.p[0] * np.array([1.0, 1.0, -1.0]), abs=1e-12)
    assert b.v == pytest.approx(mr.v[0] * np.array([1.0, 1.0, -1.0]), abs=1e-12)


def test_the_ground_stops_a_descending_body():
    b = _hover(z=-0.05)
    for _ in range(100):
        b.step(np.array([0.0, 0.0, 1.0]))
    assert b.p[2] == 0.0 and b.on_ground
    assert not np.any(b.v)


def test_a_body_with_its_motors_off_falls_ballistically_to_the_ground():
    b = _hover(z=-2.0)
    for _ in range(30):
        b.fall()
    assert b.p[2] == pytest.approx(-2.0 + 0.5 * GRAVITY * 0.3**2, abs=1e-9)
    for _ in range(100):
        b.fall()
    assert b.on_ground and not np.any(b.v)


def test_the_ideal_body_is_measured_exactly_and_the_realistic_one_late_and_noisy():
    ideal = _hover()
    assert ideal.mocap_latency == 0.0
    assert np.array_equal(ideal.measure()[0], ideal.p)
    real = ap.Body("realistic", 0.01, MultirotorParams(mocap_latency=0.012))
    assert real.mocap_latency == 0.012


def test_an_unknown_body_is_refused_with_its_name():
    with pytest.raises(ValueError, match="'wobbly'"):
        ap.Body("wobbly", 0.01)


# ------------------------------------------------------- position control and auto modes


def test_position_control_is_the_p_loop_with_px4s_limits():
    v = ap.position_control(np.zeros(3), np.array([1.0, 0.0, -0.5]), PRM, 5.0, 3.0, 1.5)
    assert v == pytest.approx([0.95, 0.0, -0.5])  # MPC_XY_P, MPC_Z_P
    v = ap.position_control(np.zeros(3), np.array([100.0, 0.0, -100.0]), PRM, 5.0, 1.5, 1.5)
    assert v == pytest.approx([5.0, 0.0, -1.5])


def test_takeoff_climbs_at_most_at_the_takeoff_speed():
    v, _ = ap.takeoff_control(np.zeros(3), np.array([0.0, 0.0, -10.0]), PRM)
    assert v[2] == pytest.approx(-1.5)  # MPC_TKO_SPEED


def test_takeoff_is_reached_within_nav_mc_alt_rad_of_its_height():
    target = np.array([0.0, 0.0, -2.5])
    assert not ap.takeoff_control(np.array([0.0, 0.0, -1.6]), target, PRM)[1]
    assert ap.takeoff_control(np.array([0.0, 0.0, -1.8]), target, PRM)[1]  # 2.5 - 0.8 = 1.7 m


def test_a_takeoff_lower_than_the_radius_is_reached_at_half_its_height():
    target = np.array([0.0, 0.0, -0.5])
    assert not ap.takeoff_control(np.array([0.0, 0.0, -0.2]), target, PRM)[1]
    assert ap.takeoff_control(np.array([0.0, 0.0, -0.3]), target, PRM)[1]


def test_takeoff_heights_count_from_home_not_from_the_origin():
    ground = 0.8  # an estimate that reads 0.8 m below its origin on the ground
    target = np.array([0.0, 0.0, ground - 2.5])
    assert not ap.takeoff_control(np.array([0.0, 0.0, ground - 1.6]), target, PRM, ground)[1]
    assert ap.takeoff_control(np.array([0.0, 0.0, ground - 1.8]), target, PRM, ground)[1]


def test_land_descends_at_the_land_speed_over_its_point():
    v = ap.land_control(np.array([0.1, 0.0, -2.0]), np.zeros(3), PRM)
    assert v == pytest.approx([-0.095, 0.0, 0.7])  # MPC_LAND_SPEED


# ------------------------------------------------------- land detector and auto-disarm


def test_the_land_detector_reads_airborne_above_five_centimetres():
    ld = ap.LandDetector()
    assert ld.update(0.0, np.array([0.0, 0.0, -0.04]), np.zeros(3), True, 1.0) is None
    assert ld.update(0.1, np.array([0.0, 0.0, -0.06]), np.zeros(3), True, 1.0) == "takeoff"
    assert not ld.landed


def test_the_land_detector_lands_after_the_trigger_time_still_on_the_ground():
    ld = ap.LandDetector()
    ld.update(0.0, np.array([0.0, 0.0, -1.0]), np.zeros(3), True, 1.0)
    ground = np.zeros(3)
    assert ld.update(5.0, ground, np.zeros(3), True, 1.0) is None
    assert ld.update(5.9, ground, np.zeros(3), True, 1.0) is None
    assert ld.update(6.0, ground, np.zeros(3), True, 1.0) == "landed"
    assert ld.landed and ld.landed_since == 6.0


def test_the_land_detector_lands_at_once_with_the_motors_off():
    ld = ap.LandDetector()
    ld.update(0.0, np.array([0.0, 0.0, -1.0]), np.zeros(3), True, 1.0)
    assert ld.update(3.0, np.zeros(3), np.zeros(3), False, 0.0) == "landed"


def test_auto_disarm_after_landing_waits_com_disarm_land():
    assert ap.auto_disarm(11.9, 10.0, 0.0, True, PRM) is None
    assert ap.auto_disarm(12.0, 10.0, 0.0, True, PRM) == "auto disarm on land"


def test_auto_disarm_before_takeoff_waits_com_disarm_prflt_from_arming():
    assert ap.auto_disarm(14.9, 0.0, 5.0, False, PRM) is None
    assert ap.auto_disarm(15.0, 0.0, 5.0, False, PRM) == "auto preflight disarming"


def test_auto_disarm_is_off_with_a_zero_time():
    prm = {**PRM, "COM_DISARM_LAND": 0.0, "COM_DISARM_PRFLT": 0.0}
    assert ap.auto_disarm(1e6, 0.0, 0.0, True, prm) is None
    assert ap.auto_disarm(1e6, 0.0, 0.0, False, prm) is None


def test_an_offboard_setpoint_lifts_a_landed_vehicle_only_when_it_asks_to_climb():
    assert not ap.offboard_flies(True, np.zeros(3), None)
    assert not ap.offboard_flies(True, np.array([1.0, 0.0, -0.04]), np.zeros(3))
    assert ap.offboard_flies(True, np.array([0.0, 0.0, -0.06]), None)
    assert ap.offboard_flies(True, np.zeros(3), np.array([0.0, 0.0, -0.2]))
    assert ap.offboard_flies(False, np.zeros(3), None)  # in the air: always


def test_the_land_detector_keeps_what_auto_disarm_needs_since_arming():
    ld = ap.LandDetector()
    ld.armed(5.0)
    assert ld.disarm_due(15.0, PRM) == "auto preflight disarming"  # 10 s armed, never took off
    ld.update(16.0, np.array([0.0, 0.0, -1.0]), np.zeros(3), True, 1.0)  # takes off
    assert ld.taken_off and ld.disarm_due(17.0, PRM) is None  # in the air
    ld.update(20.0, np.zeros(3), np.zeros(3), True, 1.0)
    ld.update(21.0, np.zeros(3), np.zeros(3), True, 1.0)  # landed at 21
    assert ld.disarm_due(22.9, PRM) is None
    assert ld.disarm_due(23.0, PRM) == "auto disarm on land"
    ld.armed(30.0)  # armed again: no take-off since
    assert not ld.taken_off
