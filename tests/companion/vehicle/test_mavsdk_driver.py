"""The MAVSDK vehicle driver: pure frame conversions, then the real MAVSDK 4
library against the PX4 stand-in (sim_harness/px4_standin)."""

from __future__ import annotations

import asyncio
import contextlib
import math
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from companion.config import VehicleConfig
from companion.frames import quat_to_matrix
from companion.mocap.base import Pose
from companion.vehicle.base import AutopilotMode, VehicleError
from companion.vehicle.mavsdk_driver import (
    GLOBAL_POSITION_HZ,
    MavsdkVehicle,
    autopilot_mode,
    check_parameter,
    enu_pose_to_ned,
    enu_yaw_to_ned_deg,
    instance_connection,
    ned_quaternion_to_enu,
    quat_to_euler,
)
from tests.ports import free_instance


S = math.sqrt(0.5)
DEG = math.pi / 180


def yaw_quat(deg: float) -> np.ndarray:
    h = deg * DEG / 2
    return np.array([math.cos(h), 0.0, 0.0, math.sin(h)])


def axis_quat(axis, deg: float) -> np.ndarray:
    h = deg * DEG / 2
    return np.concatenate([[math.cos(h)], math.sin(h) * np.asarray(axis, dtype=float)])


def same_rotation(q1, q2, tol=1e-9) -> bool:
    return abs(abs(float(np.dot(q1, q2))) - 1.0) < tol


# ------------------------------------------------------------ pure conversions


def test_enu_position_to_ned():
    p, _ = enu_pose_to_ned([1.0, 2.0, 3.0], [1, 0, 0, 0])
    np.testing.assert_allclose(p, [2.0, 1.0, -3.0])  # north = y, east = x, down = -z


def test_level_facing_east_is_ned_yaw_90():
    """Body FLU aligned with ENU (nose east) is PX4 yaw +90 deg (FRD nose east in NED)."""
    _, q = enu_pose_to_ned([0, 0, 0], [1, 0, 0, 0])
    np.testing.assert_allclose(q, [S, 0.0, 0.0, S], atol=1e-12)
    roll, pitch, yaw = quat_to_euler(q)
    assert (roll, pitch) == pytest.approx((0.0, 0.0), abs=1e-12)
    assert yaw == pytest.approx(math.pi / 2)


def test_enu_yaw_90_facing_north_is_ned_identity():
    _, q = enu_pose_to_ned([0, 0, 0], yaw_quat(90))
    np.testing.assert_allclose(q, [1.0, 0.0, 0.0, 0.0], atol=1e-12)


@pytest.mark.parametrize("enu_yaw, ned_yaw", [(0, 90), (90, 0), (45, 45), (180, -90), (-90, 180), (135, -45)])
def test_yaw_hand_cases(enu_yaw, ned_yaw):
    _, q = enu_pose_to_ned([0, 0, 0], yaw_quat(enu_yaw))
    yaw = quat_to_euler(q)[2] / DEG
    assert (yaw - ned_yaw + 180) % 360 - 180 == pytest.approx(0.0, abs=1e-9)
    assert (enu_yaw_to_ned_deg(enu_yaw) - ned_yaw + 180) % 360 - 180 == pytest.approx(0.0, abs=1e-9)


def test_roll_keeps_sign_pitch_flips_sign():
    """FLU +roll (about forward) lowers the right side, as FRD +roll does; FLU +pitch
    (about left) lowers the nose, FRD +pitch raises it."""
    _, q = enu_pose_to_ned([0, 0, 0], axis_quat([1, 0, 0], 30))  # facing east, rolled 30 deg
    roll, pitch, yaw = quat_to_euler(q)
    assert (roll / DEG, pitch / DEG, yaw / DEG) == pytest.approx((30.0, 0.0, 90.0), abs=1e-9)
    _, q = enu_pose_to_ned([0, 0, 0], axis_quat([0, 1, 0], -20))  # facing east, nose up 20 deg
    roll, pitch, yaw = quat_to_euler(q)
    assert (roll / DEG, pitch / DEG, yaw / DEG) == pytest.approx((0.0, 20.0, 90.0), abs=1e-9)


def test_quaternion_maps_vectors_consistently():
    """R_ned<-frd v = M_ned<-enu R_enu<-flu M_flu<-frd v for arbitrary attitudes."""
    rng = np.random.default_rng(1)
    m_ned_enu = np.array([[0, 1, 0], [1, 0, 0], [0, 0, -1.0]])
    m_flu_frd = np.diag([1.0, -1.0, -1.0])
    for _ in range(50):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        _, q_ned = enu_pose_to_ned([0, 0, 0], q)
        np.testing.assert_allclose(quat_to_matrix(q_ned), m_ned_enu @ quat_to_matrix(q) @ m_flu_frd, atol=1e-12)
        assert q_ned[0] >= 0
        assert same_rotation(ned_quaternion_to_enu(q_ned), q)


def test_bad_quaternion_is_refused():
    with pytest.raises(ValueError):
        enu_pose_to_ned([0, 0, 0], [0, 0, 0, 0])


def test_instance_ports():
    url = "udpin://0.0.0.0:14540"
    assert instance_connection(url, 1) == "udpin://0.0.0.0:14540"
    assert instance_connection(url, 3) == "udpin://0.0.0.0:14542"
    assert instance_connection(url, 3, instance_ports=False) == url
    assert instance_connection("udpin://0.0.0.0:14600", 3) == "udpin://0.0.0.0:14602"  # any base port
    assert instance_connection("serial:///dev/ttyAMA0:921600", 2) == "serial:///dev/ttyAMA0:921600"


def test_agent_override_wins():
    v = MavsdkVehicle(VehicleConfig(driver="mavsdk"), 4, connection="udpin://0.0.0.0:15000")
    assert v.connection == "udpin://0.0.0.0:15000"
    assert MavsdkVehicle(VehicleConfig(driver="mavsdk"), 4).connection == "udpin://0.0.0.0:14543"


class RecordingMocap:
    def __init__(self):
        self.sent = []

    def set_odometry(self, od):
        self.sent.append(("odometry", od))

    def set_vision_position_estimate(self, vpe):
        self.sent.append(("vision", vpe))


def test_mocap_messages_as_px4_ekf2_needs_them():
    """ODOMETRY in frame LOCAL_FRD (20) with estimator VISION: PX4 routes MOCAP-typed odometry to
    vehicle_mocap_odometry, which EKF2 never reads. Microsecond stamps of the measurement time."""
    from mavsdk.plugins.mocap import Odometry

    v = MavsdkVehicle(VehicleConfig(driver="mavsdk", mocap_forward="odometry"), 1, clock=lambda: 1700000000.2)
    v._mocap = rec = RecordingMocap()
    pose = Pose(meas_time=1700000000.123456, recv_time=1700000000.2, position=np.array([1.0, 2.0, 3.0]),
                quaternion=yaw_quat(0.0), velocity=np.array([1.0, 0.0, 0.0]))
    assert v.forward_mocap(pose)
    kind, od = rec.sent[-1]
    assert kind == "odometry"
    assert od.frame_id == Odometry.MavFrame.LOCAL_FRD and int(od.frame_id.value) == 1  # MAVSDK sends MAV_FRAME 20
    assert od.estimator_type == Odometry.MavEstimatorType.VISION
    # the capture time on the monotonic clock MAVSDK reads time_usec in: 76.544 ms before now
    assert od.time_usec == pytest.approx((time.monotonic() - 0.076544) * 1e6, abs=5e4)
    assert (od.position_body.x_m, od.position_body.y_m, od.position_body.z_m) == (2.0, 1.0, -3.0)
    assert (od.q.w, od.q.x, od.q.y, od.q.z) == pytest.approx((S, 0.0, 0.0, S))  # facing east: yaw 90
    assert (od.speed_body.x_m_s, od.speed_body.y_m_s, od.speed_body.z_m_s) == pytest.approx((1.0, 0.0, 0.0),
                                                                                              abs=1e-12)  # forward
    v.cfg = v.cfg.model_copy(update={"mocap_forward": "vision_position"})
    assert v.forward_mocap(pose)
    kind, vpe = rec.sent[-1]
    assert kind == "vision"
    assert (vpe.position_body.x_m, vpe.position_body.y_m, vpe.position_body.z_m) == (2.0, 1.0, -3.0)
    assert (vpe.angle_body.roll_rad, vpe.angle_body.pitch_rad, vpe.angle_body.yaw_rad) == pytest.approx(
        (0.0, 0.0, math.pi / 2))
    bad = Pose(1.0, 1.0, np.zeros(3), np.zeros(4))
    assert not v.forward_mocap(bad) and v.mocap_errors == 1  # never raises
    v.cfg = v.cfg.model_copy(update={"mocap_forward": "none"})
    assert not v.forward_mocap(pose)
    assert len(rec.sent) == 2


def test_mocap_is_forwarded_as_a_vision_position_by_default():
    """PX4 v1.16 aligns EKF2's heading from VISION_POSITION_ESTIMATE (NED) but not from ODOMETRY in
    MAVSDK's LOCAL_FRD frame: without GPS only the first arms."""
    v = MavsdkVehicle(VehicleConfig(driver="mavsdk"), 1)
    v._mocap = rec = RecordingMocap()
    assert v.forward_mocap(Pose(1.0, 1.0, np.array([1.0, 2.0, 3.0]), yaw_quat(0.0)))
    assert rec.sent[-1][0] == "vision"


def test_recommended_ev_delay_covers_capture_to_arrival():
    from companion.vehicle.mavsdk_driver import recommended_ev_delay_ms

    assert recommended_ev_delay_ms(0.012) == pytest.approx(13.0)
    assert recommended_ev_delay_ms(0.012, link_ms=0.0) == pytest.approx(12.0)
    assert math.isnan(recommended_ev_delay_ms(math.nan))


def test_forwarded_poses_give_the_mocap_latency():
    v = MavsdkVehicle(VehicleConfig(driver="mavsdk"), 1, clock=lambda: 100.0)
    v._mocap = RecordingMocap()
    for lag in (0.010, 0.020, 0.030):
        assert v.forward_mocap(Pose(100.0 - lag, 100.0, np.zeros(3), yaw_quat(0.0)))
    m = v.mocap_latency()
    assert m["n"] == 3 and m["p50"] == pytest.approx(0.020)


def test_flight_mode_mapping():
    from mavsdk.plugins.telemetry import FlightMode

    expect = {FlightMode.POSCTL: AutopilotMode.MANUAL, FlightMode.ALTCTL: AutopilotMode.MANUAL,
              FlightMode.MANUAL: AutopilotMode.MANUAL, FlightMode.STABILIZED: AutopilotMode.MANUAL,
              FlightMode.ACRO: AutopilotMode.MANUAL, FlightMode.HOLD: AutopilotMode.HOLD,
              FlightMode.OFFBOARD: AutopilotMode.OFFBOARD, FlightMode.TAKEOFF: AutopilotMode.TAKEOFF,
              FlightMode.LAND: AutopilotMode.LAND, FlightMode.RETURN_TO_LAUNCH: AutopilotMode.RTL,
              FlightMode.MISSION: AutopilotMode.OTHER, FlightMode.UNKNOWN: AutopilotMode.UNKNOWN}
    for fm, mode in expect.items():
        assert autopilot_mode(fm) == mode, fm


@pytest.mark.parametrize("name, value, ok", [
    ("EKF2_EV_CTRL", 15, True), ("EKF2_EV_CTRL", 9, True), ("EKF2_EV_CTRL", 1, False), ("EKF2_EV_CTRL", 0, False),
    ("EKF2_HGT_REF", 3, True), ("EKF2_HGT_REF", 0, False),
    ("COM_OF_LOSS_T", 1.0, True), ("COM_OF_LOSS_T", 0.5, True), ("COM_OF_LOSS_T", 5.0, False),
    ("COM_OBL_RC_ACT", 0, True), ("COM_OBL_RC_ACT", 4, True), ("COM_OBL_RC_ACT", 3, False),
    ("COM_OBL_RC_ACT", 6, False), ("COM_RC_IN_MODE", 3, True), ("COM_RC_IN_MODE", 4, False),
])
def test_parameter_checks(name, value, ok):
    got, detail = check_parameter(name, value)
    assert got is ok, detail
    assert detail


# ------------------------------------------------ against the PX4 stand-in
#
# The real MAVSDK 4 library talks UDP to sim_harness.px4_standin.PX4StandIn
# (pymavlink, PX4 SITL's port scheme: instance i sends to 14540 + i; the
# driver's agent i + 1 listens there). Every wait is bounded.

STANDIN = Path(__file__).resolve().parents[3] / "sim_harness" / "px4_standin"
needs_standin = pytest.mark.skipif(
    not STANDIN.exists(), reason="sim_harness/px4_standin does not exist yet: the MAVSDK driver is only "
                                 "tested on pure conversions until the PX4 stand-in lands")

FAST_LANDING = {"LNDMC_TRIG_TIME": 0.3, "COM_DISARM_LAND": 0.5}
MOCAP_READY = {"EKF2_EV_CTRL": 15, "EKF2_HGT_REF": 3}
MAV_CMD_DO_SET_MODE = 176
MAV_RESULT_DENIED = 2
MAV_RESULT_ACCEPTED = 0
MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAVLINK_MSG_ID_GLOBAL_POSITION_INT = 33
TM_VEL_ACC = 0x0800  # set_position_velocity_acceleration_ned: only yaw rate ignored (position NaN)
TM_VEL = 0x09C7  # set_velocity_ned: x, y, z, ax, ay, az and yaw rate ignored


def run(coro, timeout: float = 40.0):
    return asyncio.run(asyncio.wait_for(coro, timeout))


@contextlib.contextmanager
def standin(instance: int, **params):
    from sim_harness.px4_standin import PX4StandIn

    px4 = PX4StandIn(instance, plant="ideal", local_port=0, params={**FAST_LANDING, **params})
    px4.start()
    try:
        yield px4
    finally:
        px4.stop()


def vehicle(instance: int, **cfg) -> MavsdkVehicle:
    """The driver for the stand-in ``instance``: agent instance + 1 on the SITL port scheme."""
    v = MavsdkVehicle(VehicleConfig(driver="mavsdk", **cfg), instance + 1)
    assert v.connection == f"udpin://0.0.0.0:{14540 + instance}"
    return v


async def until(pred, timeout: float, what: str) -> float:
    """Poll ``pred()`` every 10 ms; the time it took, or fail naming ``what``."""
    t0 = time.monotonic()
    while not pred():
        if time.monotonic() - t0 > timeout:
            raise AssertionError(f"{what}: not within {timeout:g} s")
        await asyncio.sleep(0.01)
    return time.monotonic() - t0


async def connected(v: MavsdkVehicle, px4, mode: AutopilotMode = AutopilotMode.HOLD) -> None:
    await v.connect(5.0)
    await until(lambda: v.state().connected and v.state().mode == mode and np.all(np.isfinite(v.state().position)),
                3.0, "telemetry after connect")


@contextlib.asynccontextmanager
async def connected_standin(cfg: dict | None = None, **params):
    """A fresh stand-in (PX4 ``params``) and the driver (VehicleConfig ``cfg``) connected to it (closed after)."""
    inst = free_instance()
    with standin(inst, **params) as px4:
        v = vehicle(inst, **(cfg or {}))
        try:
            await connected(v, px4)
            yield v, px4
        finally:
            await v.close()


async def airborne(v: MavsdkVehicle, px4) -> None:
    await v.arm()
    await v.takeoff(1.2)
    await until(lambda: px4.mode == "AUTO_LOITER" and not px4.landed, 8.0, "takeoff to Hold")
    await until(lambda: v.state().in_air and v.state().mode == AutopilotMode.HOLD, 2.0, "in air and Hold in state()")


def test_connect_timeout_names_the_connection():
    inst = free_instance()
    v = vehicle(inst)  # nothing sends there
    try:
        with pytest.raises(VehicleError, match=f"udpin://0.0.0.0:{14540 + inst}"):
            run(v.connect(1.0))  # (run's own timeout: a connect that waits on would be a TimeoutError)
    finally:
        run(v.close())


@needs_standin
def test_connect_asks_for_global_position_at_the_drivers_low_rate():
    async def go():
        async with connected_standin() as (v, px4):
            asks = [c for c in px4.commands if c.command == MAV_CMD_SET_MESSAGE_INTERVAL
                    and int(c.params[0]) == MAVLINK_MSG_ID_GLOBAL_POSITION_INT]
            assert asks and asks[-1].result == MAV_RESULT_ACCEPTED
            assert asks[-1].params[1] == pytest.approx(1e6 / GLOBAL_POSITION_HZ)  # us, not PX4's 50 Hz
            assert px4._intervals[MAVLINK_MSG_ID_GLOBAL_POSITION_INT] == pytest.approx(1.0 / GLOBAL_POSITION_HZ)

    run(go())


@needs_standin
def test_connect_telemetry_preflight_and_no_parameter_written():
    async def go():
        inst = free_instance()
        with standin(inst) as px4:
            before = {n: px4.get_param(n) for n in ("EKF2_EV_CTRL", "EKF2_HGT_REF", "COM_OF_LOSS_T",
                                                    "COM_OBL_RC_ACT", "COM_RC_IN_MODE", "MIS_TAKEOFF_ALT")}
            v = vehicle(inst)
            try:
                await connected(v, px4)
                await until(lambda: v.state().health_ok, 3.0, "health")  # its own stream: it can come later
                t_before = time.time()
                s = v.state()
                np.testing.assert_allclose(s.position, [0.0, 0.0, 0.0], atol=0.05)  # ENU, on the ground
                assert not s.armed and not s.in_air and s.health_ok
                assert s.battery == pytest.approx(1.0, abs=0.02)
                assert t_before <= s.time <= time.time()  # stamped on the swarm clock (not time.monotonic)
                report = {name: (ok, detail) for name, ok, detail in await v.preflight()}
                assert list(report) == ["local position", "battery", "armable", "EKF2_EV_CTRL", "EKF2_HGT_REF",
                                        "EKF2_EV_DELAY", "COM_OF_LOSS_T", "COM_OBL_RC_ACT", "COM_RC_IN_MODE"]
                for name in ("local position", "battery", "armable", "COM_OF_LOSS_T", "COM_OBL_RC_ACT",
                             "COM_RC_IN_MODE"):
                    assert report[name][0], (name, report[name])
                # PX4's defaults do not fuse mocap: preflight says so, and says why
                assert report["EKF2_EV_CTRL"] == (False, "0: fuses nothing (mocap flight needs bits 0 horizontal "
                                                         "position and 3 yaw)")
                assert not report["EKF2_HGT_REF"][0] and "GNSS" in report["EKF2_HGT_REF"][1]
            finally:
                await v.close()
            assert px4.received["PARAM_SET"] == 0
            assert {n: px4.get_param(n) for n in before} == before
            assert px4.received["HEARTBEAT"] > 0  # MAVSDK heartbeats as a companion computer

    run(go())


@pytest.mark.slow
@needs_standin
def test_flight_setpoints_watchdog_pilot_takeover_land_and_parameters_restored():
    async def go():
        from sim_harness.px4_standin import PARAM_DEFAULTS

        inst = free_instance()
        with standin(inst, **MOCAP_READY) as px4:
            names = sorted(PARAM_DEFAULTS)
            before = {n: px4.get_param(n) for n in names}
            v = vehicle(inst, set_parameters={"COM_OF_LOSS_T": 0.8}, offboard_retries=1, yaw_deg=30.0)
            try:
                await connected(v, px4)
                assert px4.get_param("COM_OF_LOSS_T") == pytest.approx(0.8)  # configured: applied at connect
                assert all(ok for _, ok, _ in await v.preflight())
                await airborne(v, px4)
                assert px4.get_param("MIS_TAKEOFF_ALT") == pytest.approx(1.2)
                await until(lambda: abs(v.state().position[2] - 1.2) < 0.1, 5.0, "at the takeoff height (ENU z)")

                # OFFBOARD: nothing streamed yet, so the driver streams a hold for >= 1 s first
                t_start = time.monotonic()
                await v.start_offboard()
                sps = px4.setpoints_since(t_start)
                modes = [c for c in px4.commands if c.command == MAV_CMD_DO_SET_MODE and c.t >= t_start]
                assert sps and modes and modes[0].result == 0
                assert modes[0].t - sps[0].t >= 1.0
                pre = [s for s in sps if s.t < modes[0].t]
                # a stream, as PX4 wants one (over 2 Hz) before OFFBOARD; its 20 Hz rate is benchmarks' business
                assert len(pre) / (modes[0].t - pre[0].t) > 2.0
                assert px4.mode == "OFFBOARD"
                await until(lambda: v.state().mode == AutopilotMode.OFFBOARD, 1.5, "OFFBOARD in state()")

                # setpoints from a 20 Hz tick: velocity + acceleration feed-forward, NED, NaN position,
                # fixed yaw; every call is sent at once, MAVSDK re-sends in between
                a_enu = np.array([0.05, 0.1, 0.0])
                t0 = time.monotonic()
                called_at = []
                for k in range(20):
                    await asyncio.sleep(max(0.0, t0 + 0.05 * k - time.monotonic()))
                    called_at.append(time.monotonic())
                    v.set_setpoint(np.array([0.4 + 0.01 * k, -0.2, 0.1]), a_enu, 30.0)
                await asyncio.sleep(0.6)  # then the caller is silent: the 20 Hz re-send goes on
                window = px4.setpoints_since(t0)
                firsts = []
                for k, t_call in enumerate(called_at):  # every call on the wire, after it was made, in call order
                    first = next(s for s in window if abs(s.velocity[1] - (0.4 + 0.01 * k)) < 1e-6)
                    assert first.t >= t_call
                    firsts.append(first.t)
                assert firsts == sorted(firsts)
                # from the first call's setpoint on: the hold streamed before t0 can arrive after t0
                window = [s for s in window if s.t >= firsts[0]]
                idle = [s for s in window if s.t > firsts[-1]]  # the caller silent: the last call, re-sent
                assert len(idle) >= 2
                assert all(s.velocity[1] == pytest.approx(0.59, abs=1e-6) for s in idle)
                for s in window:
                    assert s.type_mask == TM_VEL_ACC and s.frame == 1 and s.accepted
                    assert all(math.isnan(x) for x in s.position)
                    np.testing.assert_allclose(s.velocity[0::2], [-0.2, -0.1], atol=1e-6)  # north, down
                    np.testing.assert_allclose(s.acceleration, [0.1, 0.05, 0.0], atol=1e-6)
                    assert s.yaw == pytest.approx(math.radians(60.0), abs=1e-6)  # heading 90 - 30
                assert idle[-1].velocity[1] == pytest.approx(0.59, abs=1e-6)  # east: the last call's

                # a stalled event loop: the watchdog thread gets zero velocity to PX4 without it
                safe_at = []
                timer = threading.Timer(0.1, lambda: (safe_at.append(time.monotonic()), v.safe_setpoint_threadsafe()))
                t_stall = time.monotonic()
                timer.start()
                deadline = time.monotonic() + 5.0
                while not safe_at and time.monotonic() < deadline:  # the loop is blocked
                    time.sleep(0.01)
                time.sleep(0.6)  # ... and stays blocked
                during = px4.setpoints_since(t_stall)
                zero = [i for i, s in enumerate(during) if np.allclose(s.velocity, 0, atol=1e-9)]
                assert safe_at and zero, "no zero setpoint reached PX4 while the loop was blocked"
                assert during[zero[0]].t >= safe_at[0]  # the watchdog's
                stalled = during[zero[0]:]
                assert len(stalled) >= 2  # MAVSDK's own threads kept sending it
                for s in stalled:
                    np.testing.assert_allclose(s.velocity, [0, 0, 0], atol=1e-9)
                    np.testing.assert_allclose(s.acceleration, [0, 0, 0], atol=1e-9)
                assert v.state().connected  # a stalled loop is not a lost link
                await asyncio.sleep(0.2)
                assert all(np.allclose(s.velocity, 0) for s in px4.setpoints_since(time.monotonic() - 0.1))

                # the pilot takes over: state() reports it with the next HEARTBEAT (PX4 sends 1 Hz)
                hb0 = px4.sent["HEARTBEAT"]
                assert px4.pilot_mode_switch("POSCTL")
                await until(lambda: v.state().mode == AutopilotMode.MANUAL, 10.0, "MANUAL in state()")
                # counted in PX4's own heartbeats: told by the next one (the one after it on a loaded machine)
                assert px4.sent["HEARTBEAT"] - hb0 <= 2
                assert v.flight_mode_name == "POSCTL"

                # stop streaming without switching modes: the pilot keeps POSCTL, no more setpoints
                await v.stop_offboard()
                t_stop = time.monotonic()
                await asyncio.sleep(0.6)
                on_the_way = len(px4.setpoints_since(t_stop))  # sent before the stop, received after it
                await asyncio.sleep(0.6)  # longer than COM_OF_LOSS_T in all
                assert len(px4.setpoints_since(t_stop)) == on_the_way  # no more setpoints
                assert px4.mode == "POSCTL" and v.state().mode == AutopilotMode.MANUAL
                assert [c for c in px4.commands if c.command == MAV_CMD_DO_SET_MODE and c.t >= t_stop] == []

                await v.land()
                await until(lambda: px4.mode == "AUTO_LAND", 1.0, "Land")
                await v.wait_landed(10.0)
                assert not px4.armed and px4.landed
            finally:
                await v.close()
            after = {n: px4.get_param(n) for n in names}
            assert after == before  # COM_OF_LOSS_T and MIS_TAKEOFF_ALT restored, nothing else touched

    run(go(), 60)


@needs_standin
def test_link_loss_and_recovery():
    async def go():
        async with connected_standin() as (v, px4):
            v.set_setpoint(np.zeros(3), np.zeros(3), 0.0)
            assert v.streaming
            px4.drop_link()
            took = await until(lambda: not v.state().connected, 10.0, "link loss")
            assert took >= 1.2, took  # not before LINK_TIMEOUT (1.5 s) without a message
            assert "no HEARTBEAT or telemetry" in v.state().detail
            await until(lambda: not v.streaming, 5.0, "streaming stopped on link loss")
            with pytest.raises(VehicleError, match="no link"):
                await v.arm()
            v.set_setpoint(np.ones(3), None, 0.0)  # lost on the way: nothing streams
            await asyncio.sleep(0.3)
            px4.restore_link()
            t1 = time.monotonic()
            await until(lambda: v.state().connected, 5.0, "link back")
            await asyncio.sleep(0.5)
            assert px4.setpoints_since(t1) == []  # no stale setpoint after the link returns
            assert not v.streaming
            v.set_setpoint(np.array([0.0, 0.0, 0.5]), None, 0.0)  # the caller resumes streaming
            await until(lambda: len(px4.setpoints_since(t1)) >= 5, 5.0, "streaming again")
            s = px4.setpoints_since(t1)[-1]
            assert s.type_mask == TM_VEL and all(math.isnan(x) for x in s.acceleration)
            np.testing.assert_allclose(s.velocity, [0.0, 0.0, -0.5], atol=1e-6)

    run(go())


@needs_standin
def test_offboard_refused_gives_a_clear_error_after_the_retries():
    async def go():
        inst = free_instance()
        with standin(inst) as px4:
            v = vehicle(inst, offboard_retries=2)
            try:
                await connected(v, px4)
                for _ in range(3):
                    px4.refuse_next(MAV_CMD_DO_SET_MODE, MAV_RESULT_DENIED)
                t0 = time.monotonic()
                with pytest.raises(VehicleError) as err:
                    await v.start_offboard()
                msg = str(err.value)
                assert f"offboard refused by the autopilot on udpin://0.0.0.0:{14540 + inst} after 3 attempts" in msg
                assert "COMMAND_DENIED" in msg  # MAVSDK's result
                tries = [c for c in px4.commands if c.command == MAV_CMD_DO_SET_MODE and c.t >= t0]
                assert [c.result for c in tries] == [MAV_RESULT_DENIED] * 3
                assert px4.mode == "AUTO_LOITER"
                # and when PX4 accepts, exit_offboard_to_hold is the one call that switches to Hold
                await v.start_offboard()
                assert px4.mode == "OFFBOARD"
                await v.exit_offboard_to_hold()
                assert px4.mode == "AUTO_LOITER" and not v.streaming
            finally:
                await v.close()

    run(go())


async def forwarded_odometry(v: MavsdkVehicle, px4, pose: Pose, *velocity):
    """Forward ``pose`` (at ENU [1, 2, 0.5]) and return the ODOMETRY sample the stand-in took (NED)."""
    n = px4.odometry_count
    assert v.forward_mocap(pose, *velocity)
    await until(lambda: px4.odometry_count > n, 1.0, "ODOMETRY")
    ev = px4.last_ev
    assert ev.source == "ODOMETRY"
    np.testing.assert_allclose(ev.position, [2.0, 1.0, -0.5], atol=1e-6)
    return ev


@needs_standin
def test_mocap_forwarding_odometry_and_vision_position():
    async def go():
        inst = free_instance()
        with standin(inst, EKF2_EV_CTRL=15) as px4:
            v = vehicle(inst, mocap_forward="odometry")
            try:
                await connected(v, px4)
                now = time.time()
                ev = await forwarded_odometry(v, px4, Pose(now - 0.01, now, np.array([1.0, 2.0, 0.5]), yaw_quat(90.0),
                                                           velocity=np.array([0.3, -0.2, 0.1])))
                np.testing.assert_allclose(ev.velocity, [-0.2, 0.3, -0.1], atol=1e-6)  # body FRD -> NED by PX4
                await until(lambda: np.allclose(v.state().position, [1.0, 2.0, 0.5], atol=1e-3), 1.0,
                            "EKF2 (stand-in) position from mocap")
                v.cfg = v.cfg.model_copy(update={"mocap_forward": "vision_position"})
                pose = Pose(now, now, np.array([-1.0, 0.5, 1.0]), yaw_quat(0.0))
                assert v.forward_mocap(pose)
                await until(lambda: px4.vision_position_count >= 1, 1.0, "VISION_POSITION_ESTIMATE")
                np.testing.assert_allclose(px4.last_ev.position, [0.5, -1.0, -1.0], atol=1e-6)
                v.cfg = v.cfg.model_copy(update={"mocap_forward": "none"})
                assert not v.forward_mocap(pose)
            finally:
                await v.close()

    run(go())


@needs_standin
def test_vision_odometry_carries_the_mocap_velocity_in_local_ned():
    """mocap_forward vision_odometry: one ODOMETRY in LOCAL_NED with the pose and the daemon's mocap
    velocity (ENU in, NED on the wire), sent through MavlinkDirect as PX4 receives it."""
    async def go():
        async with connected_standin({"mocap_forward": "vision_odometry"}, EKF2_EV_CTRL=15) as (v, px4):
            now = time.time()
            pose = Pose(now - 0.01, now, np.array([1.0, 2.0, 0.5]), yaw_quat(90.0))
            ev = await forwarded_odometry(v, px4, pose, np.array([0.3, -0.2, 0.1]))
            np.testing.assert_allclose(ev.velocity, [-0.2, 0.3, -0.1], atol=1e-6)
            ev = await forwarded_odometry(v, px4, pose)  # no velocity yet (the fit's first pose): the pose alone
            assert ev.velocity is None
            assert v.mocap_sent == 2 and v.mocap_errors == 0

    run(go())


@needs_standin
def test_the_driver_never_lets_px4_timesync_restamp_the_vision():
    """With MAVSDK's timesync enabled, MAVSDK answers PX4's TIMESYNC requests, PX4's timesync converges
    (~50 s on SITL), and PX4 then reads each vision message's time_usec as its own time: EKF2 dropped
    vision in flight. The driver leaves it off, so every pose counts at its arrival and is fused."""
    async def go():
        inst = free_instance()
        with standin(inst, EKF2_EV_CTRL=11) as px4:
            px4.timesync_convergence = 5  # half a second of answers, not PX4's 50 s
            v = vehicle(inst)
            try:
                await connected(v, px4)
                end = time.monotonic() + 2.0
                while time.monotonic() < end:
                    now = time.time()
                    assert v.forward_mocap(Pose(now - 0.005, now, np.array([1.0, 2.0, 0.5]), yaw_quat(90.0)))
                    await asyncio.sleep(0.02)
                assert px4.sent["TIMESYNC"] >= 10  # PX4's requests went out
                assert px4.timesync_samples == 0 and not px4.timesync_converged
                assert px4.last_ev.t_sample == px4.last_ev.t  # the arrival time
                np.testing.assert_allclose(v.state().position, [1.0, 2.0, 0.5], atol=1e-3)  # fused
            finally:
                await v.close()

    run(go())


@needs_standin
def test_kill_stops_the_motors():
    async def go():
        async with connected_standin() as (v, px4):
            await v.arm()
            await until(lambda: v.state().armed, 1.5, "armed")
            await v.kill()
            await until(lambda: not px4.armed, 1.0, "disarmed by kill")
            await until(lambda: not v.state().armed, 1.5, "disarmed in state()")

    run(go())


def test_preflight_waits_for_the_first_health_and_battery_telemetry():
    """Judged on telemetry, not on its absence: a battery that reports 0.2 s after connecting is no
    'no battery telemetry' failure."""
    async def go():
        v = MavsdkVehicle(VehicleConfig(driver="mavsdk"), 1)

        async def arrive():
            await asyncio.sleep(0.2)
            with v._lock:
                v._health, v._battery = object(), 0.9

        task = asyncio.ensure_future(arrive())
        t0 = time.monotonic()
        assert await v.wait_for_telemetry(3.0)
        assert time.monotonic() - t0 >= 0.15  # it waited for the reading
        await task
        v2 = MavsdkVehicle(VehicleConfig(driver="mavsdk"), 2)
        assert not await v2.wait_for_telemetry(0.1)  # none comes: it gives up after the timeout
    asyncio.run(go())


class RecordingDirect:
    def __init__(self):
        self.sent = []

    def send_message(self, msg):
        self.sent.append(msg)


class FakeRawSystem:
    def get_system_id(self):
        return 3


def test_the_ekf_origin_goes_out_as_set_gps_global_origin_in_mavlink_units():
    import json as _json

    from companion.config import EkfOrigin

    v = MavsdkVehicle(VehicleConfig(driver="mavsdk", ekf_origin=EkfOrigin(latitude=47.5, longitude=8.25,
                                                                          altitude=400.0)), 3, clock=lambda: 12.5)
    v._direct, v._raw = RecordingDirect(), FakeRawSystem()
    assert v.send_ekf_origin() and v.origin_sent == 1
    (msg,) = v._direct.sent
    assert msg.message_name == "SET_GPS_GLOBAL_ORIGIN" and msg.target_system_id == 3
    assert _json.loads(msg.fields_json) == {"target_system": 3, "latitude": 475000000, "longitude": 82500000,
                                            "altitude": 400000, "time_usec": 12500000}
    v._direct = None
    assert not v.send_ekf_origin()  # no plugin: nothing sent, nothing raised


def test_the_ekf_origin_is_sent_once_vision_is_fused_and_until_a_global_position_arrives(monkeypatch):
    """Only with poses forwarded and a valid local position for ekf_origin.delay; again while no
    GLOBAL_POSITION_INT comes; never once one does."""
    from types import SimpleNamespace

    from companion.config import EkfOrigin
    from companion.vehicle import mavsdk_driver as M

    monkeypatch.setattr(M, "ORIGIN_RETRY", 0.3)

    async def go():
        v = MavsdkVehicle(VehicleConfig(driver="mavsdk", ekf_origin=EkfOrigin(delay=1.0)), 1)
        v._direct, v._raw = RecordingDirect(), FakeRawSystem()
        v._health = SimpleNamespace(is_local_position_ok=True, is_global_position_ok=False)
        task = asyncio.ensure_future(v._origin_monitor())
        try:
            await asyncio.sleep(0.8)
            assert v.origin_sent == 0  # no pose forwarded yet: vision fusion cannot have started
            v.mocap_sent = 1
            t_fused = time.monotonic()
            await until(lambda: v.origin_sent >= 1, 5.0, "the first origin")
            assert time.monotonic() - t_fused >= 1.0  # not before the local position was valid for delay
            await until(lambda: v.origin_sent >= 2, 5.0, "the origin again")  # no global position came
            with v._lock:
                v._last_global_rx = time.monotonic() + 100.0  # GLOBAL_POSITION_INT from now on
            sent = v.origin_sent
            await asyncio.sleep(0.8)
            assert v.origin_sent == sent
        finally:
            task.cancel()
    asyncio.run(go())
