"""The PX4 stand-in against the real MAVSDK (mavsdk.asyncio, 4.x) and raw pymavlink, on loopback UDP.

The ``test_mavsdk_*`` tests share one stand-in and one MAVSDK instance and
run in file order as one flight (connect, health, params, arm, takeoff,
offboard, pilot switch, land). The ``test_raw_*`` tests each start their own
stand-in and talk MAVLink with pymavlink, for what MAVSDK cannot show (it
re-sends the last offboard setpoint by itself, so the offboard-loss timeout
is driven from pymavlink). Every wait is bounded.
"""

from __future__ import annotations

import asyncio
import math
import os
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from sim_harness.px4_standin import NAV_STATES, PARAM_DEFAULTS, PX4StandIn, custom_mode_of, nav_state_of_custom_mode  # noqa: E402

mavsdk = pytest.importorskip("mavsdk")
from mavsdk.asyncio import Autopilot, ComponentType, Configuration, Mavsdk, Vehicle  # noqa: E402
from mavsdk.asyncio.plugins.action import ActionAsync, ActionError, ActionResult  # noqa: E402
from mavsdk.asyncio.plugins.offboard import (  # noqa: E402
    AccelerationNed,
    OffboardAsync,
    OffboardError,
    OffboardResult,
    PositionNedYaw,
    VelocityNedYaw,
)
from mavsdk.asyncio.plugins.param import ParamAsync  # noqa: E402
from mavsdk.asyncio.plugins.telemetry import FlightMode, TelemetryAsync  # noqa: E402
from tests.ports import free_instance  # noqa: E402


# the test_mavsdk_* tests are one ordered flight on one module fixture: the file stays in one xdist worker
pytestmark = pytest.mark.xdist_group("px4_standin_flight")

ROOT = Path(__file__).resolve().parents[2]

# --------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------

def wait_until(pred, timeout: float, poll: float = 0.01) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(poll)
    return bool(pred())


class LoopThread:
    """An asyncio loop in a thread: the MAVSDK objects live across tests (module scope)."""

    def __init__(self) -> None:
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, name="mavsdk-test-loop", daemon=True)
        self.thread.start()

    def run(self, coro, timeout: float):
        async def bounded():
            return await asyncio.wait_for(coro, timeout)

        return asyncio.run_coroutine_threadsafe(bounded(), self.loop).result(timeout + 5.0)

    def close(self) -> None:
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(5.0)
        if not self.thread.is_alive():
            self.loop.close()


async def first(agen, pred=lambda _: True):
    """First item of a MAVSDK subscription that satisfies pred (the subscription is closed after)."""
    try:
        async for item in agen:
            if pred(item):
                return item
    finally:
        await agen.aclose()


class RawGCS:
    """A minimal pymavlink ground station on its own UDP socket, talking to one stand-in."""

    def __init__(self, px4: PX4StandIn, sysid: int = 245, compid: int = 190) -> None:
        self.px4 = px4
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.dest = ("127.0.0.1", px4.local_port)
        self.mav = mavlink.MAVLink(self, srcSystem=sysid, srcComponent=compid)
        self.rx = mavlink.MAVLink(None)
        self.rx.robust_parsing = True
        self.msgs: deque = deque(maxlen=50_000)
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self.thread = threading.Thread(target=self._loop, daemon=True)
        self.thread.start()
        self.heartbeat()

    def write(self, buf: bytes) -> None:
        self.sock.sendto(buf, self.dest)

    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                data, _ = self.sock.recvfrom(65535)
            except (TimeoutError, OSError):
                continue
            for m in self.rx.parse_buffer(data) or []:
                with self._lock:
                    self.msgs.append((time.monotonic(), m))

    def close(self) -> None:
        self._stop.set()
        self.thread.join(2.0)
        self.sock.close()

    def heartbeat(self) -> None:
        self.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)

    def since(self, t: float, mtype: str | None = None) -> list:
        with self._lock:
            return [(tt, m) for tt, m in self.msgs if tt >= t and (mtype is None or m.get_type() == mtype)]

    def wait(self, mtype: str, pred=lambda m: True, timeout: float = 2.0, since: float | None = None):
        t0 = time.monotonic() if since is None else since
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            for _, m in self.since(t0, mtype):
                if pred(m):
                    return m
            time.sleep(0.005)
        return None

    def command(self, cmd: int, *params: float, target: int | None = None, timeout: float = 2.0) -> int | None:
        p = list(params) + [0.0] * (7 - len(params))
        t0 = time.monotonic()
        tsys = self.px4.system_id if target is None else target
        self.mav.command_long_send(tsys, 1, cmd, 0, *p)
        ack = self.wait("COMMAND_ACK", lambda m: m.command == cmd, timeout, since=t0)
        return None if ack is None else ack.result

    def command_int(self, cmd: int, p1=0.0, p2=0.0, p3=0.0, p4=0.0, x=0, y=0, z=0.0, timeout: float = 2.0) -> int | None:
        t0 = time.monotonic()
        self.mav.command_int_send(self.px4.system_id, 1, mavlink.MAV_FRAME_GLOBAL, cmd, 0, 0, p1, p2, p3, p4, x, y, z)
        ack = self.wait("COMMAND_ACK", lambda m: m.command == cmd, timeout, since=t0)
        return None if ack is None else ack.result

    def set_mode(self, main: int, sub: int = 0) -> int | None:
        return self.command(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub)

    def velocity(self, vx: float, vy: float, vz: float, yaw: float = 0.0) -> None:
        mask = 0b0000_1001_1100_0111  # ignore position, acceleration, yaw rate (as MAVSDK set_velocity_ned)
        self.mav.set_position_target_local_ned_send(0, self.px4.system_id, 1, mavlink.MAV_FRAME_LOCAL_NED, mask,
                                                    0, 0, 0, vx, vy, vz, 0, 0, 0, yaw, 0)

    def param_set(self, name: str, value: float, ptype: int) -> None:
        raw = struct.unpack("<f", struct.pack("<i", int(value)))[0] if ptype == mavlink.MAV_PARAM_TYPE_INT32 else value
        t0 = time.monotonic()
        self.mav.param_set_send(self.px4.system_id, 1, name.encode(), raw, ptype)
        assert self.wait("PARAM_VALUE", lambda m: m.param_id == name, 2.0, since=t0) is not None


class Streamer:
    """Send velocity setpoints from a thread at a fixed rate until stopped."""

    def __init__(self, gcs: RawGCS, v=(0.0, 0.0, 0.0), hz: float = 20.0) -> None:
        self.gcs, self.v, self.period = gcs, v, 1.0 / hz
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        nxt = time.monotonic()
        while not self._stop.is_set():
            self.gcs.velocity(*self.v)
            nxt += self.period
            self._stop.wait(max(0.0, nxt - time.monotonic()))

    def stop(self) -> float:
        self._stop.set()
        self.thread.join(2.0)
        return time.monotonic()


@pytest.fixture
def raw():
    """Factory: a started stand-in (ephemeral port, free instance) and a RawGCS on it; both closed after."""
    made: list = []

    def make(**kw):
        kw.setdefault("plant", "ideal")
        px4 = PX4StandIn(free_instance(), local_port=0, **kw).start()
        gcs = RawGCS(px4)
        made.append((px4, gcs))
        assert gcs.wait("HEARTBEAT", timeout=3.0) is not None, "no heartbeat from the stand-in"
        return px4, gcs

    yield make
    for px4, gcs in made:
        gcs.close()
        px4.stop()


def _takeoff(px4: PX4StandIn, gcs: RawGCS, alt: float = 1.2) -> None:
    gcs.param_set("MIS_TAKEOFF_ALT", alt, mavlink.MAV_PARAM_TYPE_REAL32)
    assert gcs.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mavlink.MAV_RESULT_ACCEPTED
    assert gcs.command(mavlink.MAV_CMD_NAV_TAKEOFF, *([math.nan] * 7)) == mavlink.MAV_RESULT_ACCEPTED
    assert wait_until(lambda: px4.mode == "AUTO_LOITER" and -px4.position_ned[2] > alt - 0.1, 8.0), (px4.mode, px4.position_ned)


# --------------------------------------------------------------------------
# pure encoding
# --------------------------------------------------------------------------


def test_custom_mode_encoding_matches_px4_custom_mode_h():
    # union px4_custom_mode { uint16 reserved; uint8 main_mode; uint8 sub_mode; }
    assert custom_mode_of("OFFBOARD") == 6 << 16 == 393216
    assert custom_mode_of("POSCTL") == 3 << 16
    assert custom_mode_of("AUTO_LOITER") == (4 << 16) | (3 << 24)
    assert custom_mode_of("AUTO_TAKEOFF") == (4 << 16) | (2 << 24)
    assert custom_mode_of("AUTO_LAND") == (4 << 16) | (6 << 24)
    assert custom_mode_of("AUTO_RTL") == (4 << 16) | (5 << 24)
    assert custom_mode_of("MANUAL") == 1 << 16
    assert custom_mode_of("TERMINATION") == 10 << 16
    for name in NAV_STATES:
        if name != "DESCEND":
            assert nav_state_of_custom_mode(custom_mode_of(name)) == name
    assert nav_state_of_custom_mode(custom_mode_of("DESCEND")) == "AUTO_LAND"


# --------------------------------------------------------------------------
# MAVSDK: one flight, tests in order
# --------------------------------------------------------------------------


@dataclass
class Flight:
    px4: PX4StandIn
    loop: LoopThread
    mavsdk: Mavsdk
    system: object
    telemetry: TelemetryAsync
    action: ActionAsync
    offboard: OffboardAsync
    param: ParamAsync

    def run(self, coro, timeout: float = 10.0):
        return self.loop.run(coro, timeout)


@pytest.fixture(scope="module")
def flight():
    loop = LoopThread()
    instance = free_instance()
    px4 = PX4StandIn(instance, local_port=0).start()  # realistic plant
    config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)

    async def connect():
        m = Mavsdk(config)
        await m.add_any_connection(f"udpin://0.0.0.0:{14540 + instance}")
        system = await m.first_autopilot(timeout_s=10.0)  # None if not discovered within the 10 s
        return m, system

    m, system = loop.run(connect(), 15.0)
    plugins = {}
    try:
        assert system is not None, "MAVSDK did not discover the stand-in"

        async def make_plugins():
            return (TelemetryAsync(system), ActionAsync(system), OffboardAsync(system), ParamAsync(system))

        tel, act, off, par = loop.run(make_plugins(), 5.0)
        plugins = {"tel": tel, "act": act, "off": off, "par": par}
        yield Flight(px4, loop, m, system, tel, act, off, par)
    finally:
        for p in plugins.values():
            p.destroy()
        m.destroy()
        px4.stop()
        loop.close()


def test_mavsdk_connects_and_discovers(flight: Flight):
    f = flight
    assert f.run(f.system.get_system_id()) == f.px4.system_id == 1 + f.px4.instance
    assert f.run(f.system.autopilot_type()) == Autopilot.PX4
    assert f.run(f.system.vehicle_type()) == Vehicle.MULTICOPTER
    assert f.run(f.system.is_connected())
    # what MAVSDK 4.1 asked for at connection, all answered ACCEPTED
    assert wait_until(lambda: any(c.command == mavlink.MAV_CMD_REQUEST_MESSAGE and c.params[0] == 148 for c in f.px4.commands), 3.0)
    asked = {(c.command, c.params[0]): c.result for c in list(f.px4.commands)}
    assert asked[(mavlink.MAV_CMD_REQUEST_MESSAGE, 148.0)] == mavlink.MAV_RESULT_ACCEPTED  # AUTOPILOT_VERSION
    assert f.px4.sent["AUTOPILOT_VERSION"] >= 1
    # MAVSDK's own 1 Hz heartbeat: the stand-in streams to whoever sends it
    assert wait_until(lambda: f.px4.received["HEARTBEAT"] >= 1, 3.0)


def test_mavsdk_health_all_ok_and_armable(flight: Flight):
    f = flight
    health = f.run(first(f.telemetry.subscribe_health(), lambda h: h.is_armable and h.is_home_position_ok), 10.0)
    assert health.is_gyrometer_calibration_ok and health.is_accelerometer_calibration_ok
    assert health.is_magnetometer_calibration_ok
    assert health.is_local_position_ok and health.is_global_position_ok and health.is_home_position_ok
    assert health.is_armable
    assert f.run(first(f.telemetry.subscribe_health_all_ok(), lambda ok: ok), 5.0) is True
    assert f.run(first(f.telemetry.subscribe_flight_mode()), 5.0) == FlightMode.HOLD  # PX4 boots into Hold
    assert f.run(first(f.telemetry.subscribe_in_air()), 5.0) is False


def test_mavsdk_param_read_returns_table_value(flight: Flight):
    f = flight
    assert f.run(f.param.get_param_float("COM_OF_LOSS_T")) == pytest.approx(1.0)
    assert f.run(f.param.get_param_int("COM_RC_IN_MODE")) == 3
    assert f.run(f.param.get_param_int("EKF2_EV_CTRL")) == 0
    assert f.run(f.param.get_param_float("MPC_XY_VEL_P_ACC")) == pytest.approx(1.8)
    assert f.run(f.param.get_param_int("COM_OBL_RC_ACT")) == 0


def test_mavsdk_arm_refused_when_not_armable_or_nacked(flight: Flight):
    f = flight
    f.px4.set_armable(False)
    try:
        assert f.run(first(f.telemetry.subscribe_health(), lambda h: not h.is_armable), 5.0)
        with pytest.raises(ActionError) as e:
            f.run(f.action.arm())
        assert e.value.result == ActionResult.COMMAND_DENIED
        assert not f.px4.armed
    finally:
        f.px4.set_armable(True)
    assert f.run(first(f.telemetry.subscribe_health(), lambda h: h.is_armable), 5.0)
    f.px4.refuse_next(mavlink.MAV_CMD_COMPONENT_ARM_DISARM)
    with pytest.raises(ActionError):
        f.run(f.action.arm())
    assert not f.px4.armed


def test_mavsdk_arm_and_takeoff_to_1_2_m(flight: Flight):
    f = flight
    f.run(f.action.set_takeoff_altitude(1.2))
    assert f.px4.get_param("MIS_TAKEOFF_ALT") == pytest.approx(1.2)
    f.run(f.action.arm())
    assert f.px4.armed
    assert f.run(first(f.telemetry.subscribe_armed(), lambda a: a), 3.0)
    f.run(f.action.takeoff())
    assert f.run(first(f.telemetry.subscribe_in_air(), lambda x: x), 10.0)
    pos = f.run(first(f.telemetry.subscribe_position(), lambda p: p.relative_altitude_m > 1.1), 15.0)
    assert pos.relative_altitude_m < 1.4
    assert f.run(first(f.telemetry.subscribe_flight_mode(), lambda m: m == FlightMode.HOLD), 5.0)
    assert f.px4.mode == "AUTO_LOITER"
    time.sleep(1.0)
    assert -f.px4.position_ned[2] == pytest.approx(1.2, abs=0.15)


def test_mavsdk_offboard_start_without_setpoint_refused(flight: Flight):
    f = flight
    n_set_mode = sum(1 for c in f.px4.commands if c.command == mavlink.MAV_CMD_DO_SET_MODE)
    with pytest.raises(OffboardError) as e:
        f.run(f.offboard.start())
    # MAVSDK 4.1 refuses by itself, before asking the autopilot (the stand-in's own refusal:
    # test_raw_offboard_refused_without_setpoints_then_loss_failsafe)
    assert e.value.result == OffboardResult.NO_SETPOINT_SET
    assert sum(1 for c in f.px4.commands if c.command == mavlink.MAV_CMD_DO_SET_MODE) == n_set_mode
    assert f.px4.mode == "AUTO_LOITER"


def test_mavsdk_offboard_start_after_setpoints(flight: Flight):
    f = flight
    t0 = time.monotonic()
    f.run(f.offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0)))
    # one set_* call: MAVSDK keeps sending it (at ~20 Hz) by itself
    assert wait_until(lambda: len(f.px4.setpoints_since(t0)) >= 15, 10.0), len(f.px4.setpoints_since(t0))
    before = f.px4.setpoints_since(t0)
    assert all(s.accepted for s in before)
    f.run(f.offboard.start())
    assert f.px4.mode == "OFFBOARD"
    assert f.px4.custom_mode == 393216
    assert f.run(first(f.telemetry.subscribe_flight_mode(), lambda m: m == FlightMode.OFFBOARD), 3.0)
    assert f.run(f.offboard.is_active())


def test_mavsdk_stream_velocity_acceleration_with_nan_position_at_20_hz(flight: Flight):
    f = flight
    sent = []

    async def stream():
        period = 0.05
        nxt = time.monotonic()
        for k in range(40):
            vx, ax = round(0.30 + 0.005 * k, 3), 0.2
            sent.append(vx)
            await f.offboard.set_position_velocity_acceleration_ned(
                PositionNedYaw(math.nan, math.nan, math.nan, 0.0),
                VelocityNedYaw(vx, 0.0, 0.0, 0.0),
                AccelerationNed(ax, 0.0, 0.0),
            )
            nxt += period
            await asyncio.sleep(max(0.0, nxt - time.monotonic()))

    t0 = time.monotonic()
    f.run(stream(), 10.0)
    time.sleep(0.1)
    got = [s for s in f.px4.setpoints_since(t0) if s.velocity[0] >= 0.299]
    # type_mask: only YAW_RATE_IGNORE; position sent as NaN -> velocity control with acceleration feed-forward
    assert {s.type_mask for s in got} == {mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE}
    assert all(s.frame == mavlink.MAV_FRAME_LOCAL_NED for s in got)
    assert all(all(math.isnan(x) for x in s.raw[0:3]) for s in got)
    assert all(all(math.isnan(x) for x in s.position) for s in got)
    assert all(s.accepted for s in got)
    for s in got:
        assert s.acceleration == pytest.approx((0.2, 0.0, 0.0), abs=1e-6)
        assert s.velocity[1:] == (0.0, 0.0)
    # every value sent arrived, first in the order sent (the 20 Hz is this test's own pacing; rates: benchmarks/)
    first_seen: dict[float, float] = {}
    for s in got:
        first_seen.setdefault(round(s.velocity[0], 3), s.t)
    assert set(sent) <= set(first_seen), sorted(set(sent) - set(first_seen))
    times = [first_seen[v] for v in sent]
    assert times == sorted(times)
    # each call is sent at once, and MAVSDK's own re-send runs as well: at least one arrival per call
    assert len(got) >= len(sent)
    # the plant follows: north velocity builds up
    assert f.px4.velocity_ned[0] > 0.2


def test_mavsdk_resends_last_setpoint_by_itself(flight: Flight):
    f = flight
    last = f.px4.setpoints[-1]
    t0 = time.monotonic()
    time.sleep(1.5)
    again = f.px4.setpoints_since(t0)
    # MAVSDK 4.1 keeps streaming the last setpoint (at ~20 Hz): offboard never times out while it runs
    assert len(again) >= 2, len(again)
    assert again[-1].t - t0 > f.px4.get_param("COM_OF_LOSS_T")  # still coming past the offboard-loss timeout
    assert all(s.velocity == last.velocity and s.acceleration == last.acceleration for s in again)
    assert f.px4.mode == "OFFBOARD"


def test_mavsdk_sees_pilot_mode_switch(flight: Flight):
    f = flight
    assert f.px4.pilot_mode_switch("POSCTL")
    assert f.px4.mode == "POSCTL"
    assert f.run(first(f.telemetry.subscribe_flight_mode(), lambda m: m == FlightMode.POSCTL), 3.0)
    time.sleep(0.3)
    assert f.px4.mode == "POSCTL"  # MAVSDK's setpoints keep flowing, the pilot's choice stands
    f.run(f.offboard.stop())  # MAVSDK: stop streaming, then Hold
    assert f.px4.mode == "AUTO_LOITER"
    n = f.px4.setpoint_count
    time.sleep(0.3)
    assert f.px4.setpoint_count == n


def test_mavsdk_land_and_disarm(flight: Flight):
    f = flight
    f.run(f.action.land())
    assert f.run(first(f.telemetry.subscribe_flight_mode(), lambda m: m == FlightMode.LAND), 3.0)
    assert f.run(first(f.telemetry.subscribe_in_air(), lambda x: not x), 15.0) is False
    assert f.run(first(f.telemetry.subscribe_armed(), lambda a: not a), 10.0) is False
    assert f.px4.landed and not f.px4.armed
    assert f.px4.position_ned[2] == pytest.approx(0.0, abs=0.02)
    assert any("auto disarm" in t for _, _, t in f.px4.statustexts), list(f.px4.statustexts)


# --------------------------------------------------------------------------
# raw pymavlink
# --------------------------------------------------------------------------


def test_raw_heartbeat_identity_and_connection_answers(raw):
    px4, gcs = raw()
    t0 = time.monotonic()
    hb = gcs.wait("HEARTBEAT", timeout=2.0, since=t0)
    assert hb.get_srcSystem() == px4.system_id and hb.get_srcComponent() == 1
    assert hb.type == mavlink.MAV_TYPE_QUADROTOR and hb.autopilot == mavlink.MAV_AUTOPILOT_PX4
    assert hb.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert not hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.custom_mode == custom_mode_of("AUTO_LOITER") and hb.system_status == mavlink.MAV_STATE_STANDBY
    # the telemetry MAVSDK's plugins read
    time.sleep(2.2)
    types = {m.get_type() for _, m in gcs.since(t0)}
    for t in ("SYS_STATUS", "EXTENDED_SYS_STATE", "BATTERY_STATUS", "HOME_POSITION", "GLOBAL_POSITION_INT", "GPS_RAW_INT",
              "LOCAL_POSITION_NED", "ATTITUDE", "ATTITUDE_QUATERNION", "ODOMETRY", "ALTITUDE"):
        assert t in types, t
    n_hb = len(gcs.since(t0, "HEARTBEAT"))
    assert n_hb >= 2  # a stream (1 Hz), not a single one
    sys_status = gcs.wait("SYS_STATUS", since=t0)
    assert sys_status.onboard_control_sensors_health & mavlink.MAV_SYS_STATUS_PREARM_CHECK
    assert sys_status.onboard_control_sensors_health & mavlink.MAV_SYS_STATUS_SENSOR_GPS
    # AUTOPILOT_VERSION via REQUEST_MESSAGE and the legacy command; sent before the ACK like PX4
    t1 = time.monotonic()
    assert gcs.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 148, math.nan) == mavlink.MAV_RESULT_ACCEPTED
    av = gcs.wait("AUTOPILOT_VERSION", since=t1)
    need = (mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
            | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
            | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
            | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE)
    assert av.capabilities & need == need
    assert av.flight_sw_version >> 8 == 0x011000  # v1.16.0
    assert gcs.command(mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1) == mavlink.MAV_RESULT_ACCEPTED
    assert gcs.command(mavlink.MAV_CMD_REQUEST_PROTOCOL_VERSION, 1) == mavlink.MAV_RESULT_ACCEPTED
    assert px4.sent["PROTOCOL_VERSION"] == 1
    assert gcs.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 242) == mavlink.MAV_RESULT_ACCEPTED  # HOME_POSITION
    # what PX4 would not help with
    assert gcs.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 397) == mavlink.MAV_RESULT_DENIED  # COMPONENT_METADATA
    assert gcs.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 395) == mavlink.MAV_RESULT_DENIED  # COMPONENT_INFORMATION
    assert gcs.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 12345, 1e5) == mavlink.MAV_RESULT_FAILED
    assert gcs.command(mavlink.MAV_CMD_DO_SET_SERVO, 1, 1500) == mavlink.MAV_RESULT_UNSUPPORTED
    assert gcs.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, target=px4.system_id + 1, timeout=0.5) is None
    assert not px4.armed
    t2 = time.monotonic()
    gcs.mav.mission_request_list_send(px4.system_id, 1, mavlink.MAV_MISSION_TYPE_MISSION)
    assert gcs.wait("MISSION_COUNT", lambda m: m.count == 0, since=t2) is not None
    gcs.mav.file_transfer_protocol_send(0, px4.system_id, 1, [1, 0, 0, 4] + [0] * 247)  # OpenFileRO
    nak = gcs.wait("FILE_TRANSFER_PROTOCOL", since=t2)
    assert nak is not None and nak.payload[3] == 129 and nak.payload[5] == 4  # NAK of OpenFileRO
    gcs.mav.ping_send(123456, 7, 0, 0)
    assert gcs.wait("PING", lambda m: m.seq == 7 and m.target_system == 245, since=t2) is not None
    # home
    px4.set_home(47.4, 8.55, 500.0)
    hp = gcs.wait("HOME_POSITION", lambda m: m.latitude == 474000000, since=t2)
    assert hp is not None and hp.altitude == 500000


def test_raw_set_message_interval_changes_rate(raw):
    px4, gcs = raw()
    assert gcs.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_ATTITUDE, 20_000) == mavlink.MAV_RESULT_ACCEPTED
    t_ask = time.monotonic()
    assert gcs.command(mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_ATTITUDE) == mavlink.MAV_RESULT_ACCEPTED
    iv = gcs.wait("MESSAGE_INTERVAL", lambda m: m.message_id == mavlink.MAVLINK_MSG_ID_ATTITUDE, since=t_ask)
    assert iv is not None and iv.interval_us == 20_000
    time.sleep(0.2)
    t0 = time.monotonic()
    time.sleep(1.0)
    n = len(gcs.since(t0, "ATTITUDE"))
    # 50 Hz now: faster than ATTITUDE_QUATERNION's 30 Hz from the same telemetry loop, where its default 20 Hz
    # was slower (counted in the same window: the machine's load slows both alike; the rates are benchmarks')
    assert n > len(gcs.since(t0, "ATTITUDE_QUATERNION")), n
    assert gcs.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_ATTITUDE, -1) == mavlink.MAV_RESULT_ACCEPTED
    time.sleep(0.1)
    t1 = time.monotonic()
    time.sleep(0.5)
    assert gcs.since(t1, "ATTITUDE") == []


def test_raw_parameter_protocol(raw):
    px4, gcs = raw()
    t0 = time.monotonic()
    gcs.mav.param_request_list_send(px4.system_id, 1)
    assert wait_until(lambda: len({m.param_id for _, m in gcs.since(t0, "PARAM_VALUE")}) == len(PARAM_DEFAULTS), 5.0)
    values = {m.param_id: m for _, m in gcs.since(t0, "PARAM_VALUE")}
    for name in ("EKF2_EV_CTRL", "EKF2_HGT_REF", "COM_OF_LOSS_T", "COM_OBL_RC_ACT", "COM_RC_IN_MODE",
                 "MPC_XY_VEL_P_ACC", "MIS_TAKEOFF_ALT", "COM_DISARM_LAND", "NAV_RCL_ACT"):
        assert name in values
        assert values[name].param_count == len(PARAM_DEFAULTS)
    ints = {"EKF2_EV_CTRL": 0, "EKF2_HGT_REF": 1, "COM_OBL_RC_ACT": 0, "COM_RC_IN_MODE": 3, "NAV_RCL_ACT": 2}
    for name, want in ints.items():
        m = values[name]
        assert m.param_type == mavlink.MAV_PARAM_TYPE_INT32
        assert struct.unpack("<i", struct.pack("<f", m.param_value))[0] == want  # byte-wise, as PX4
    floats = {"COM_OF_LOSS_T": 1.0, "MPC_XY_VEL_P_ACC": 1.8, "MIS_TAKEOFF_ALT": 2.5, "COM_DISARM_LAND": 2.0}
    for name, want in floats.items():
        assert values[name].param_type == mavlink.MAV_PARAM_TYPE_REAL32
        assert values[name].param_value == pytest.approx(want)
    # read by name and by index
    t1 = time.monotonic()
    gcs.mav.param_request_read_send(px4.system_id, 1, b"COM_OF_LOSS_T", -1)
    assert gcs.wait("PARAM_VALUE", lambda m: m.param_id == "COM_OF_LOSS_T", since=t1).param_value == pytest.approx(1.0)
    gcs.mav.param_request_read_send(px4.system_id, 1, b"", values["NAV_RCL_ACT"].param_index)
    assert gcs.wait("PARAM_VALUE", lambda m: m.param_id == "NAV_RCL_ACT", since=t1) is not None
    # set: echoed and applied
    gcs.param_set("COM_OF_LOSS_T", 0.5, mavlink.MAV_PARAM_TYPE_REAL32)
    assert px4.get_param("COM_OF_LOSS_T") == pytest.approx(0.5)
    gcs.param_set("COM_OBL_RC_ACT", 5, mavlink.MAV_PARAM_TYPE_INT32)
    assert px4.get_param("COM_OBL_RC_ACT") == 5
    # unknown: PX4 answers with a STATUSTEXT only
    t2 = time.monotonic()
    gcs.mav.param_request_read_send(px4.system_id, 1, b"NO_SUCH_PARAM", -1)
    st = gcs.wait("STATUSTEXT", lambda m: "unknown param" in m.text, since=t2)
    assert st is not None and gcs.since(t2, "PARAM_VALUE") == []


def test_raw_arming_rules(raw):
    px4, gcs = raw(params={"COM_DISARM_PRFLT": 0.5})
    arm = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
    px4.set_armable(False)
    assert gcs.command(arm, 1) == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
    px4.set_armable(True)
    px4.refuse_next(arm, mavlink.MAV_RESULT_DENIED)
    assert gcs.command(arm, 1) == mavlink.MAV_RESULT_DENIED
    assert gcs.command(arm, 1) == mavlink.MAV_RESULT_ACCEPTED and px4.armed
    t0 = time.monotonic()
    assert gcs.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_HEARTBEAT) == mavlink.MAV_RESULT_ACCEPTED
    hb = gcs.wait("HEARTBEAT", lambda m: m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED, 1.0, since=t0)
    assert hb is not None and hb.system_status == mavlink.MAV_STATE_ACTIVE
    # COM_DISARM_PRFLT: disarms when not taking off
    assert wait_until(lambda: not px4.armed, 2.0)
    # mode changes are always accepted while disarmed (UserModeIntention), arming then checks the mode
    assert gcs.set_mode(6) == mavlink.MAV_RESULT_ACCEPTED and px4.mode == "OFFBOARD"
    assert gcs.command(arm, 1) == mavlink.MAV_RESULT_TEMPORARILY_REJECTED  # no offboard signal
    assert gcs.set_mode(3) == mavlink.MAV_RESULT_ACCEPTED and px4.mode == "POSCTL"
    assert gcs.command(arm, 1) == mavlink.MAV_RESULT_TEMPORARILY_REJECTED  # no manual control (no RC)
    assert gcs.set_mode(4, 6) == mavlink.MAV_RESULT_ACCEPTED and px4.mode == "AUTO_LAND"
    assert gcs.command(arm, 1) == mavlink.MAV_RESULT_TEMPORARILY_REJECTED  # Land prevents arming
    assert gcs.set_mode(4, 3) == mavlink.MAV_RESULT_ACCEPTED
    assert gcs.command(mavlink.MAV_CMD_DO_FLIGHTTERMINATION, 1) == mavlink.MAV_RESULT_DENIED  # not armed
    assert not px4.armed


def test_raw_offboard_refused_without_setpoints_then_loss_failsafe(raw):
    px4, gcs = raw(params={"MIS_TAKEOFF_ALT": 1.2, "COM_DISARM_LAND": 0.5})
    _takeoff(px4, gcs)
    # armed, no setpoints: OFFBOARD is rejected (offboardCheck / UserModeIntention::change)
    assert gcs.set_mode(6) == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
    assert px4.mode == "AUTO_LOITER"
    assert any("not available" in t for _, _, t in px4.statustexts)
    # setpoints first, then OFFBOARD
    st = Streamer(gcs, v=(0.0, 0.0, 0.0))
    try:
        time.sleep(0.6)
        assert gcs.set_mode(6) == mavlink.MAV_RESULT_ACCEPTED
        assert px4.mode == "OFFBOARD"
        time.sleep(0.3)
    finally:
        t_stop = st.stop()
    # loss: after COM_OF_LOSS_T (1.0 s) without setpoints -> COM_OBL_RC_ACT 0: Position mode
    assert wait_until(lambda: px4.mode != "OFFBOARD", 10.0)
    lost_after = time.monotonic() - t_stop
    assert lost_after >= 0.9, lost_after  # not before COM_OF_LOSS_T
    assert px4.mode == "POSCTL" and px4.failsafe == "POSCTL" and px4.user_mode == "OFFBOARD"
    hb = gcs.wait("HEARTBEAT", lambda m: m.custom_mode == custom_mode_of("POSCTL"), 2.0)
    assert hb is not None and hb.system_status == mavlink.MAV_STATE_CRITICAL
    # setpoints back: the mode fallback clears (ClearCondition::WhenConditionClears) -> OFFBOARD again
    st = Streamer(gcs, v=(0.0, 0.0, 0.0))
    try:
        assert wait_until(lambda: px4.mode == "OFFBOARD", 5.0)
        assert px4.failsafe is None
        gcs.param_set("COM_OBL_RC_ACT", 5, mavlink.MAV_PARAM_TYPE_INT32)  # Hold
        gcs.param_set("COM_OF_LOSS_T", 2.0, mavlink.MAV_PARAM_TYPE_REAL32)  # longer: only a lower bound shows it
        time.sleep(0.2)
    finally:
        t_stop = st.stop()
    assert wait_until(lambda: px4.mode != "OFFBOARD", 10.0)
    lost_after = time.monotonic() - t_stop
    assert lost_after >= 1.9, lost_after  # the new COM_OF_LOSS_T, not the 1.0 s before it
    assert px4.mode == "AUTO_LOITER"
    assert -px4.position_ned[2] == pytest.approx(1.2, abs=0.2)  # held in the air throughout
    # land with COMMAND_INT, auto disarm
    assert gcs.command_int(mavlink.MAV_CMD_NAV_LAND, 0, 0, 0, math.nan, 0x7FFFFFFF, 0x7FFFFFFF, math.nan) == mavlink.MAV_RESULT_ACCEPTED
    assert px4.mode == "AUTO_LAND"
    assert wait_until(lambda: not px4.armed, 8.0)


def test_raw_setpoint_type_mask_and_frames(raw):
    px4, gcs = raw()
    M = mavlink
    send = gcs.mav.set_position_target_local_ned_send
    sysid = px4.system_id
    vel_only = 0b0000_1101_1100_0111
    pos_only = 0b0000_1001_1111_1000  # ignore velocity, acceleration, yaw rate
    nan = math.nan
    t0 = time.monotonic()
    send(0, sysid, 1, M.MAV_FRAME_LOCAL_NED, pos_only, 1.0, 2.0, -3.0, 9, 9, 9, 9, 9, 9, 0.5, 0)
    send(0, sysid, 1, M.MAV_FRAME_LOCAL_NED, vel_only, 9, 9, 9, 0.1, 0.2, 0.3, 9, 9, 9, 0, 0)
    send(0, sysid, 1, M.MAV_FRAME_LOCAL_NED, M.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE, nan, nan, nan, 0.4, 0, 0, 0.5, 0, 0, 0, 0)
    send(0, sysid, 1, M.MAV_FRAME_BODY_NED, vel_only, 0, 0, 0, 1.0, 0, 0, 0, 0, 0, 0, 0)
    send(0, sysid, 1, M.MAV_FRAME_LOCAL_OFFSET_NED, vel_only, 0, 0, 0, 1.0, 0, 0, 0, 0, 0, 0, 0)  # unsupported
    send(0, sysid + 1, 1, M.MAV_FRAME_LOCAL_NED, vel_only, 0, 0, 0, 1.0, 0, 0, 0, 0, 0, 0, 0)  # not for us
    send(0, sysid, 1, M.MAV_FRAME_LOCAL_NED, 0b0000_1110_0011_1111 | M.POSITION_TARGET_TYPEMASK_FORCE_SET,
         0, 0, 0, 0, 0, 0, 1, 1, 1, 0, 0)  # force: not supported
    assert wait_until(lambda: len(px4.setpoints_since(t0)) == 7, 2.0)
    sp = px4.setpoints_since(t0)
    assert sp[0].position == (1.0, 2.0, -3.0) and all(math.isnan(x) for x in sp[0].velocity + sp[0].acceleration)
    assert sp[0].yaw == 0.5 and math.isnan(sp[0].yaw_rate) and sp[0].type_mask == pos_only
    assert sp[1].velocity == pytest.approx((0.1, 0.2, 0.3)) and all(math.isnan(x) for x in sp[1].position)
    assert all(math.isnan(x) for x in sp[2].position) and sp[2].velocity[0] == pytest.approx(0.4)
    assert sp[2].acceleration[0] == pytest.approx(0.5)
    assert sp[3].velocity == pytest.approx((1.0, 0.0, 0.0))  # body -> local with yaw 0
    assert [s.accepted for s in sp] == [True, True, True, True, False, False, False]
    assert px4.setpoint_count >= 7


def test_raw_offboard_position_and_velocity_control(raw):
    px4, gcs = raw(params={"MIS_TAKEOFF_ALT": 1.0, "NAV_ACC_RAD": 0.5, "COM_DISARM_LAND": 0.3})
    _takeoff(px4, gcs, 1.0)
    st = Streamer(gcs, v=(1.0, 0.0, 0.0))
    try:
        time.sleep(0.3)
        assert gcs.set_mode(6) == mavlink.MAV_RESULT_ACCEPTED
        x0 = px4.position_ned[0]
        time.sleep(2.0)
        # the ideal body's velocity loop (P = MPC_XY_VEL_P_ACC = 1.8): 2 s - (1 - e^-3.6) / 1.8 = 1.46 m
        assert px4.position_ned[0] - x0 == pytest.approx(1.46, abs=0.2)
        assert px4.velocity_ned[0] == pytest.approx(1.0, abs=0.05)
    finally:
        st.stop()
    # position setpoint, velocity ignored: P control to the target (MPC_XY_P, MPC_Z_P)
    mask = 0b0000_1101_1111_1000
    end = time.monotonic() + 3.0
    while time.monotonic() < end:
        gcs.mav.set_position_target_local_ned_send(0, px4.system_id, 1, mavlink.MAV_FRAME_LOCAL_NED, mask,
                                                   0.0, 0.5, -1.5, 0, 0, 0, 0, 0, 0, 0, 0)
        time.sleep(0.05)
    assert px4.mode == "OFFBOARD"
    assert px4.position_ned == pytest.approx([0.0, 0.5, -1.5], abs=0.1)
    lpn = gcs.wait("LOCAL_POSITION_NED", since=time.monotonic())
    assert (lpn.x, lpn.y, lpn.z) == pytest.approx((0.0, 0.5, -1.5), abs=0.12)  # NED on the wire
    # Return: inside RTL_MIN_DIST the cone keeps the altitude (>= 2 NAV_ACC_RAD), home is 0.5 m away: land there
    assert gcs.command(mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH) == mavlink.MAV_RESULT_ACCEPTED
    assert px4.mode == "AUTO_RTL"
    assert wait_until(lambda: not px4.armed, 8.0)
    assert px4.landed and math.hypot(*px4.position_ned[:2]) < 0.5


def fused_into_local_position(gcs, xyz, since: float) -> bool:
    """LOCAL_POSITION_NED shows ``xyz`` after ``since`` and the next one still does. Not simply the first after
    ``since``: one encoded just before the stand-in took the pose can arrive after it (a loaded CI run)."""
    near = lambda m: (m.x, m.y, m.z) == pytest.approx(xyz, abs=1e-6)  # noqa: E731
    first = gcs.wait("LOCAL_POSITION_NED", near, since=since)
    if first is None:
        return False
    later = [m for t, m in gcs.since(since, "LOCAL_POSITION_NED")]
    after = later[later.index(first) + 1:] or [gcs.wait("LOCAL_POSITION_NED", since=time.monotonic())]
    return after[0] is not None and near(after[0])


def test_raw_external_vision_counted_then_fused(raw):
    px4, gcs = raw()
    nan = math.nan
    cov = [nan] + [0.0] * 20

    def odom():  # ENU: 1 m east, 2 m north, 0.3 m up
        gcs.mav.odometry_send(0, mavlink.MAV_FRAME_LOCAL_ENU, mavlink.MAV_FRAME_BODY_FRD, 1.0, 2.0, 0.3,
                              [1, 0, 0, 0], nan, nan, nan, nan, nan, nan, cov, cov)

    for _ in range(5):
        odom()
        time.sleep(0.02)
    assert wait_until(lambda: px4.odometry_count == 5, 1.0)
    assert px4.last_ev.position == pytest.approx([2.0, 1.0, -0.3])
    t0 = time.monotonic()
    lpn = gcs.wait("LOCAL_POSITION_NED", since=t0)
    assert (lpn.x, lpn.y, lpn.z) == pytest.approx((0.0, 0.0, 0.0), abs=1e-6)  # EKF2_EV_CTRL = 0: not fused
    gcs.param_set("EKF2_EV_CTRL", 3, mavlink.MAV_PARAM_TYPE_INT32)  # horizontal + vertical position
    odom()
    t1 = time.monotonic()
    assert fused_into_local_position(gcs, (2.0, 1.0, -0.3), since=t1)
    sys_status = gcs.wait("SYS_STATUS", since=t1)
    assert sys_status.onboard_control_sensors_present & mavlink.MAV_SYS_STATUS_SENSOR_VISION_POSITION
    gcs.mav.vision_position_estimate_send(0, 3.0, 4.0, -0.5, 0, 0, 0)
    assert wait_until(lambda: px4.vision_position_count == 1, 1.0)
    t2 = time.monotonic()
    assert fused_into_local_position(gcs, (3.0, 4.0, -0.5), since=t2)
    assert px4.position_ned == pytest.approx([0.0, 0.0, 0.0])  # the truth is unchanged


def test_raw_vision_is_stamped_by_timesync_once_it_converges(raw):
    """PX4 sends TIMESYNC requests at 10 Hz. Until its timesync has enough answers (CONVERGENCE_WINDOW),
    a vision message counts at its arrival; after, at its own time_usec in PX4's clock. A stamp in
    another clock (UNIX time) then lands decades away, and EKF2 never fuses it."""
    px4, gcs = raw(params={"EKF2_EV_CTRL": 3})
    px4.timesync_convergence = 5
    assert gcs.wait("TIMESYNC", lambda m: m.tc1 == 0, 1.0) is not None  # a request
    gcs.mav.vision_position_estimate_send(int(time.time() * 1e6), 3.0, 4.0, -0.5, 0, 0, 0)
    assert wait_until(lambda: px4.vision_position_count == 1, 1.0)
    assert px4.last_ev.t_sample == px4.last_ev.t  # not converged: the arrival time
    assert fused_into_local_position(gcs, (3.0, 4.0, -0.5), since=time.monotonic())
    local_t0 = time.monotonic()  # the GCS answers in its own clock, as MAVSDK with timesync on does
    answered = 0
    deadline = time.monotonic() + 3.0
    while not px4.timesync_converged and time.monotonic() < deadline:
        req = gcs.wait("TIMESYNC", lambda m: m.tc1 == 0, 0.5, since=time.monotonic())
        if req is not None:
            gcs.mav.timesync_send(int((time.monotonic() - local_t0) * 1e9), req.ts1)
            answered += 1
    assert px4.timesync_converged and answered >= 5
    t_cap = time.monotonic() - 0.02  # captured 20 ms ago, stamped in the GCS's clock
    gcs.mav.vision_position_estimate_send(int((t_cap - local_t0) * 1e6), 1.0, 1.0, -1.0, 0, 0, 0)
    assert wait_until(lambda: px4.vision_position_count == 2, 1.0)
    assert px4.last_ev.t_sample == pytest.approx(t_cap, abs=0.005)
    gcs.mav.vision_position_estimate_send(int(time.time() * 1e6), 5.0, 5.0, -1.0, 0, 0, 0)  # UNIX time
    assert wait_until(lambda: px4.vision_position_count == 3, 1.0)
    assert px4.last_ev.t_sample - time.monotonic() > 1e8  # decades ahead
    lpn = gcs.wait("LOCAL_POSITION_NED", since=time.monotonic() + 0.05)
    assert (lpn.x, lpn.y) != pytest.approx((5.0, 5.0), abs=0.5)  # not fused


def test_raw_drop_and_restore_link(raw):
    px4, gcs = raw()
    t_drop = time.monotonic()
    px4.drop_link(0.6)
    assert not px4.link_up
    assert wait_until(lambda: px4.link_up, 5.0)
    assert time.monotonic() - t_drop >= 0.6  # back by itself, not before its time
    assert gcs.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 148) == mavlink.MAV_RESULT_ACCEPTED
    px4.drop_link(None)  # until restored: what follows cannot outlast the drop
    sent = sum(px4.sent.values())
    assert gcs.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 148, timeout=0.3) is None  # ignored
    time.sleep(0.3)
    assert not px4.link_up
    assert sum(px4.sent.values()) == sent  # nothing sent
    px4.restore_link()
    assert px4.link_up
    assert gcs.wait("ATTITUDE", since=time.monotonic(), timeout=5.0) is not None


def test_raw_disarm_in_air_refused_kill_and_termination(raw):
    px4, gcs = raw(params={"MIS_TAKEOFF_ALT": 0.6})
    _takeoff(px4, gcs, 0.6)
    arm = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
    assert gcs.command(arm, 0) == mavlink.MAV_RESULT_TEMPORARILY_REJECTED and px4.armed  # not landed
    assert gcs.command(arm, 0, 21196) == mavlink.MAV_RESULT_ACCEPTED  # kill (MAVSDK Action.kill)
    assert not px4.armed
    assert wait_until(lambda: px4.position_ned[2] >= 0.0 and px4.landed, 2.0)  # fell
    # flight termination, on a second stand-in
    px4b, gcsb = raw(params={"MIS_TAKEOFF_ALT": 0.6})
    _takeoff(px4b, gcsb, 0.6)
    assert gcsb.command(mavlink.MAV_CMD_DO_FLIGHTTERMINATION, 1) == mavlink.MAV_RESULT_ACCEPTED
    assert px4b.mode == "TERMINATION"
    hb = gcsb.wait("HEARTBEAT", lambda m: m.custom_mode == custom_mode_of("TERMINATION"), 2.0)
    assert hb.system_status == mavlink.MAV_STATE_FLIGHT_TERMINATION
    assert wait_until(lambda: px4b.landed and not px4b.armed, 2.0)
    assert gcsb.command(arm, 1) == mavlink.MAV_RESULT_TEMPORARILY_REJECTED  # until reboot
    assert gcsb.set_mode(4, 3) == mavlink.MAV_RESULT_TEMPORARILY_REJECTED


def test_program_runs_and_exits_0_on_sigterm():
    instance = free_instance()
    listen = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    listen.bind(("127.0.0.1", 14540 + instance))
    listen.settimeout(3.0)
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.Popen(
        [sys.executable, "-m", "sim_harness.px4_standin", "--instance", str(instance), "--local-port", "0",
         "--plant", "ideal", "--log-level", "WARNING"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env, cwd=str(ROOT),
    )
    try:
        rx = mavlink.MAVLink(None)
        rx.robust_parsing = True
        hb = None
        end = time.monotonic() + 8.0
        while hb is None and time.monotonic() < end:
            try:
                data, _ = listen.recvfrom(65535)
            except TimeoutError:
                continue
            for m in rx.parse_buffer(data) or []:
                if m.get_type() == "HEARTBEAT":
                    hb = m
        assert hb is not None and hb.get_srcSystem() == 1 + instance
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=5.0)
        assert proc.returncode == 0, err.decode()
        assert b"sysid" in out
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5.0)
        listen.close()


def test_raw_takeoff_climbs_above_home_where_the_estimate_reads_below_its_origin(raw):
    """takeoff.cpp: MIS_TAKEOFF_ALT above home, which is where the estimate stood at the take-off (SIH's GNSS
    height reads -0.3 to -0.8 m on the ground), not above the estimate's origin."""
    px4, gcs = raw(ground_z=-0.8, params={"MIS_TAKEOFF_ALT": 1.2})
    _takeoff(px4, gcs, 1.2)
    time.sleep(3.0)
    assert -px4.position_ned[2] == pytest.approx(1.2, abs=0.05)  # truth: 1.2 m above the ground


def test_the_stand_in_and_the_sim_vehicle_take_off_and_land_alike():
    """One emulated autopilot (companion.models.autopilot): the stand-in, stepped by hand on its own vehicle
    tick, and the daemon's sim vehicle, stepped at the same 100 Hz, climb the same way, report Hold at the
    same height, and land at the same speed."""
    from companion.vehicle.base import AutopilotMode
    from companion.vehicle.sim import SimVehicle

    px4 = PX4StandIn(free_instance(), plant="ideal", local_port=0, params={"MIS_TAKEOFF_ALT": 1.5})
    now = [0.0]
    sim = SimVehicle(plant="ideal", T=0.01, dt=0.01, clock=lambda: now[0])
    sim._connected = True
    assert px4._cmd_arm_disarm((1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)) == mavlink.MAV_RESULT_ACCEPTED
    assert px4._cmd_takeoff((math.nan,) * 7) == mavlink.MAV_RESULT_ACCEPTED
    asyncio.run(sim.arm())
    asyncio.run(sim.takeoff(1.5))
    hold_at = {}
    for k in range(1, 1201):  # 6 s of take-off, then 6 s of landing
        now[0] = k * 0.01
        if k == 600:
            assert px4._mode_cmd("AUTO_LAND") == mavlink.MAV_RESULT_ACCEPTED
            asyncio.run(sim.land())
        px4._tick(now[0])
        sim._step()
        z_px4, z_sim = -px4.position_ned[2], sim.state().position[2]
        assert z_px4 == pytest.approx(z_sim, abs=0.02), k
        if px4.mode == "AUTO_LOITER":
            hold_at.setdefault("px4", z_px4)
        if sim.state().mode == AutopilotMode.HOLD:
            hold_at.setdefault("sim", z_sim)
        if k == 599:
            assert z_sim == pytest.approx(1.5, abs=0.02)
        if k == 750:  # descending at MPC_LAND_SPEED
            assert -px4.velocity_ned[2] == pytest.approx(-0.7, abs=0.01)
            assert sim.state().velocity[2] == pytest.approx(-0.7, abs=0.01)
    # both report Hold once 0.8 m (NAV_MC_ALT_RAD) short of the 1.5 m
    assert hold_at["px4"] == pytest.approx(hold_at["sim"], abs=0.02)
    assert hold_at["sim"] == pytest.approx(0.7, abs=0.03)
    # landed, and disarmed LNDMC_TRIG_TIME + COM_DISARM_LAND (3 s) after the touchdown, both
    assert not px4.armed and not sim.state().armed
