"""The ``mavsdk`` vehicle driver: one PX4 autopilot through MAVSDK 4.x.

MAVSDK 4 is the native binding (``mavsdk.asyncio``: ctypes over the MAVSDK
C++ core, which runs its own I/O, timer and callback threads; no
mavsdk_server, no gRPC). What this driver relies on, as read in the binding
and the MAVSDK/PX4 sources and checked against a MAVLink stand-in:

* ``Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER)``
  makes MAVSDK heartbeat as MAV_TYPE_ONBOARD_CONTROLLER; ``add_any_connection``
  opens the link (``udpin://0.0.0.0:14540``), ``first_autopilot(timeout_s)``
  waits for PX4 (``None`` on timeout).
* Offboard: ``set_velocity_ned`` sends SET_POSITION_TARGET_LOCAL_NED with
  type_mask 0x09C7 (velocity + yaw); ``set_position_velocity_acceleration_ned``
  sends type_mask 0x0800 (only yaw rate ignored) with our NaN position, which
  PX4's mavlink_receiver turns into a trajectory setpoint with no position:
  velocity control with acceleration feed-forward. Each ``set_*`` call sends at
  once and MAVSDK then re-sends the last setpoint at 20 Hz from its own timer
  thread -- but it stops doing so on the first non-OFFBOARD heartbeat more
  than 3 s after the plugin was made or ``start()`` was called, so before
  ``start()`` we must keep calling ``set_*`` ourselves (the streaming task).
  ``Offboard.stop()`` switches PX4 to Hold; the only other way to end
  MAVSDK's re-sending is to destroy the plugin (``deinit`` removes the timer),
  which is what ``stop_offboard`` does.
* The ``set_*`` calls of the synchronous plugin (``mavsdk.plugins.offboard``)
  only take a mutex and queue a MAVLink message (about 50 us); the asyncio
  wrapper merely runs them in an executor thread. So they may be called from
  any thread, which is what ``safe_setpoint_threadsafe`` does (see there).
* Telemetry is subscribed on the synchronous plugin: MAVSDK calls us on its
  callback thread and we update a lock-protected state. Unlike the asyncio
  generators (a queue drained by the event loop) this keeps ``state()`` and
  the link timer truthful while the event loop stalls: a stalled loop must
  not look like a lost link once it resumes. Flight mode, armed and health
  come with every HEARTBEAT (PX4 sends it at 1 Hz and refuses to change that
  rate), position/velocity with LOCAL_POSITION_NED. GLOBAL_POSITION_INT (only
  "EKF2 has a global position" is read from it) is asked for at
  GLOBAL_POSITION_HZ instead of PX4's 50 Hz; the attitude is not subscribed
  (nothing used it): fewer Python callbacks competing with the tick.
* Mocap: ``Mocap.set_odometry`` with ``frame_id`` LOCAL_FRD (MAV_FRAME 20;
  MAVSDK fills child_frame_id BODY_FRD). PX4 1.16's handle_message_odometry
  accepts pose frames LOCAL_NED/ENU/FRD/FLU; MAVSDK's other choice,
  MOCAP_NED (MAV_FRAME 14), would have its position dropped by PX4. We send
  the NED-aligned pose (our ENU world turned NED) as that earth-fixed FRD
  frame with estimator_type VISION: PX4 publishes VISION/VIO/UNKNOWN odometry
  as vehicle_visual_odometry, the topic EKF2 fuses, but MOCAP odometry as
  vehicle_mocap_odometry, which EKF2 does not read -- so "mocap" must not be
  said here. ``set_vision_position_estimate`` sends NED
  position + roll/pitch/yaw. Timestamps are the capture time on this
  computer's monotonic clock, the clock MAVSDK reads ``time_usec`` in. MAVSDK's
  timesync is not enabled, so PX4's never converges on this link and PX4
  stamps each vision message with its arrival time (EKF2_EV_DELAY covers the
  latency); with it, PX4 read our stamps as its own time ~50 s after boot.
* Parameters through ``Param.get/set_param_int/float``; takeoff height through
  ``Action.set_takeoff_altitude``, which writes PX4's MIS_TAKEOFF_ALT -- the
  one parameter this driver writes without ``set_parameters`` naming it; it
  writes it only when it differs and restores it in ``close()``.

Frames: the interface is ENU (x east, y north, z up) with body FLU; PX4 is NED
with body FRD. ``yaw_deg`` is an ENU yaw (0 = facing east, counter-clockwise
positive); PX4 receives the heading 90 - yaw_deg.
"""

from __future__ import annotations

import asyncio
import logging
import math
import re
import threading
import time
from collections import deque
from typing import Callable

import numpy as np

from ..config import VehicleConfig
from ..frames import enu_to_ned, quat_mul, quat_to_matrix
from ..mocap.base import Pose
from .base import AutopilotMode, Vehicle, VehicleError, VehicleState

log = logging.getLogger("companion.vehicle.mavsdk")

LINK_TIMEOUT = 1.5  # s without HEARTBEAT or telemetry: the link is lost
STREAM_HZ = 20.0  # setpoint streaming rate
PRESTREAM = 1.2  # s of setpoints before OFFBOARD is requested: PX4 wants 1 s as it sees them, and the first one can
# reach it tens of ms after it was sent on a loaded machine (a test saw the mode command 0.988 s after it)
LOCAL_POSITION_FRESH = 0.5  # s: LOCAL_POSITION_NED this recent counts as a valid local position
BATTERY_MIN = 0.3  # preflight: remaining fraction
COMMAND_TIMEOUT = 10.0  # s: bound on one MAVSDK command (MAVSDK retries and times out itself first)
PARAM_TIMEOUT = 5.0  # s: bound on one parameter read/write
PREFLIGHT_WAIT = 5.0  # s: preflight waits this long for the first health and battery telemetry
GLOBAL_POSITION_HZ = 2.0  # GLOBAL_POSITION_INT asked for (PX4 default 50 Hz); fresh within 1 s: see _origin_monitor
ORIGIN_RETRY = 3.0  # s between SET_GPS_GLOBAL_ORIGIN attempts while EKF2 shows no global position
ORIGIN_ATTEMPTS = 5
LATENCY_REPORT_AFTER = 200  # forwarded poses before the mocap latency vs EKF2_EV_DELAY is reported

BASE_PORT = 14540  # PX4 SITL: instance i sends to 14540 + i

# ----------------------------------------------------------------- pure helpers

_S = math.sqrt(0.5)
Q_NED_ENU = np.array([0.0, _S, _S, 0.0])  # the ENU->NED axis swap (a 180 deg turn about (1, 1, 0)/sqrt 2)
Q_FLU_FRD = np.array([0.0, 1.0, 0.0, 0.0])  # body FRD->FLU (180 deg about x); both are their own inverse


def instance_connection(url: str, agent_id: int, instance_ports: bool = True) -> str:
    """PX4 SITL's port scheme: with ``instance_ports`` and a ``udpin://HOST:PORT`` URL,
    agent i (1-based) listens on PORT + i - 1 (14540 + i - 1 for SITL's default);
    any other URL (serial, udpout, tcp) is used as given."""
    m = re.fullmatch(r"udpin://([^:/]*):(\d+)", url.strip())
    if not instance_ports or m is None:
        return url
    return f"udpin://{m.group(1)}:{int(m.group(2)) + agent_id - 1}"


def _normalise(q) -> np.ndarray:
    q = np.asarray(q, dtype=float).reshape(4)
    n = np.linalg.norm(q)
    if not np.isfinite(n) or n < 1e-9:
        raise ValueError(f"not a rotation quaternion: {q}")
    q = q / n
    return q if q[0] >= 0 else -q  # one of the two signs, w >= 0


def enu_pose_to_ned(p, q) -> tuple[np.ndarray, np.ndarray]:
    """ENU position and body(FLU)->ENU quaternion (w, x, y, z) -> NED position and
    body(FRD)->NED quaternion, as PX4 wants them (w >= 0)."""
    q_ned = quat_mul(quat_mul(Q_NED_ENU, _normalise(q)), Q_FLU_FRD)
    return enu_to_ned(p), _normalise(q_ned)


def ned_quaternion_to_enu(q_ned) -> np.ndarray:
    """body(FRD)->NED quaternion -> body(FLU)->ENU (the inverse of ``enu_pose_to_ned``)."""
    return _normalise(quat_mul(quat_mul(Q_NED_ENU, _normalise(q_ned)), Q_FLU_FRD))


def quat_to_euler(q) -> tuple[float, float, float]:
    """(w, x, y, z) -> roll, pitch, yaw (rad), ZYX (aerospace) convention."""
    w, x, y, z = _normalise(q)
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


def enu_yaw_to_ned_deg(yaw_enu_deg: float) -> float:
    """ENU yaw (0 = east, counter-clockwise) -> PX4 heading (0 = north, clockwise), in (-180, 180]."""
    h = (90.0 - yaw_enu_deg) % 360.0
    return h - 360.0 if h > 180.0 else h


_MODES = {
    "MANUAL": AutopilotMode.MANUAL, "ALTCTL": AutopilotMode.MANUAL, "POSCTL": AutopilotMode.MANUAL,
    "ACRO": AutopilotMode.MANUAL, "STABILIZED": AutopilotMode.MANUAL, "RATTITUDE": AutopilotMode.MANUAL,
    "HOLD": AutopilotMode.HOLD, "TAKEOFF": AutopilotMode.TAKEOFF, "LAND": AutopilotMode.LAND,
    "OFFBOARD": AutopilotMode.OFFBOARD, "RETURN_TO_LAUNCH": AutopilotMode.RTL,
    "MISSION": AutopilotMode.OTHER, "FOLLOW_ME": AutopilotMode.OTHER, "READY": AutopilotMode.OTHER,
    "UNKNOWN": AutopilotMode.UNKNOWN,
}


def autopilot_mode(flight_mode) -> AutopilotMode:
    """MAVSDK's Telemetry.FlightMode -> AutopilotMode (any pilot mode is MANUAL)."""
    return _MODES.get(getattr(flight_mode, "name", str(flight_mode)), AutopilotMode.OTHER)


# PX4 parameters preflight reads (never writes): name -> (check, what it should be)
_RC_IN_MODES = {0: "RC only", 1: "joystick only", 2: "RC and joystick with fallback", 3: "RC or joystick, keep first",
                4: "stick input disabled"}
_OBL_ACTIONS = {0: "position mode", 1: "altitude mode", 2: "stabilized", 3: "return", 4: "land", 5: "hold",
                6: "terminate", 7: "disarm"}


def check_parameter(name: str, value: float) -> tuple[bool, str]:
    """Judge one PX4 parameter for mocap offboard flight; (ok, detail)."""
    if name == "EKF2_EV_CTRL":
        v = int(value)
        parts = [n for bit, n in ((1, "horizontal position"), (2, "vertical position"), (4, "velocity"), (8, "yaw"))
                 if v & bit]
        ok = bool(v & 1) and bool(v & 8)
        return ok, f"{v}: fuses {', '.join(parts) or 'nothing'}" + (
            "" if ok else " (mocap flight needs bits 0 horizontal position and 3 yaw)")
    if name == "EKF2_HGT_REF":
        v = int(value)
        names = {0: "barometer", 1: "GNSS", 2: "range sensor", 3: "vision"}
        return v == 3, f"{v}: {names.get(v, 'unknown')}" + ("" if v == 3 else " (3 = vision for mocap height)")
    if name == "COM_OF_LOSS_T":
        ok = 0.0 < value <= 1.0
        return ok, f"{value:g} s" + ("" if ok else " (offboard loss should be acted on within 1 s)")
    if name == "COM_OBL_RC_ACT":
        v = int(value)
        ok = v in (0, 1, 2, 4, 5)
        return ok, f"{v}: {_OBL_ACTIONS.get(v, 'unknown')}" + (
            "" if ok else " (return, terminate or disarm on offboard loss is unsafe in a swarm)")
    if name == "COM_RC_IN_MODE":
        v = int(value)
        return v != 4, f"{v}: {_RC_IN_MODES.get(v, 'other')}" + (
            " (a pilot cannot take over)" if v == 4 else "")
    return True, f"{value:g}"


def recommended_ev_delay_ms(latency_s: float, link_ms: float = 1.0) -> float:
    """EKF2_EV_DELAY (ms) for a measured capture -> MAVSDK latency: PX4 v1.16 stamps a vision pose
    with its arrival time (timestamp_sample = arrival), so EKF2_EV_DELAY must cover the whole
    capture -> arrival time; ``link_ms`` adds the MAVLink hop (serial at 921600 baud: about 1 ms)."""
    return max(0.0, latency_s * 1e3 + link_ms) if math.isfinite(latency_s) else math.nan


PREFLIGHT_PARAMETERS = ("EKF2_EV_CTRL", "EKF2_HGT_REF", "EKF2_EV_DELAY", "COM_OF_LOSS_T", "COM_OBL_RC_ACT",
                        "COM_RC_IN_MODE")
TAKEOFF_ALT_PARAM = "MIS_TAKEOFF_ALT"


def _import_mavsdk():
    try:
        import mavsdk  # noqa: F401
        from mavsdk.asyncio import ComponentType, Configuration, Mavsdk  # noqa: F401
    except ImportError as exc:  # pragma: no cover - a broken install
        raise VehicleError(f"the mavsdk driver needs the 'mavsdk' (>= 4) package: {exc}") from None


# ----------------------------------------------------------------- the driver

# The Mavsdk instance of every vehicle not closed yet. The C++ core aborts the process
# when a Mavsdk instance is destroyed while a System or plugin of it is still alive,
# which the garbage collector can bring about for a vehicle dropped without close()
# (it collects the whole cycle in no particular order). Pinned here, the instance
# outlives its Systems and plugins: it lives until close(), or until exit, where the
# binding's atexit hook destroys it children-first.
_PINNED: dict[int, object] = {}


class MavsdkVehicle(Vehicle):
    """PX4 through MAVSDK 4.x; see the module docstring for what is relied on."""

    def __init__(self, cfg: VehicleConfig, agent_id: int, *, connection: str | None = None,
                 clock: Callable[[], float] = time.time):
        self.cfg = cfg
        self.agent_id = agent_id
        self.connection = connection or instance_connection(cfg.connection, agent_id, cfg.instance_ports)
        self.clock = clock  # the swarm clock (VehicleState.time, mocap timestamps)
        self._lock = threading.Lock()  # telemetry, written on MAVSDK's callback thread
        self._off_lock = threading.Lock()  # the offboard plugin and the latest setpoint
        self._mavsdk = None
        self._system = None  # mavsdk.asyncio System
        self._raw = None  # its mavsdk.System (for the synchronous plugins)
        self._telemetry = None
        self._offboard = None
        self._mocap = None
        self._action = None
        self._param = None
        self._is_connected_sub = None
        self._tasks: list[asyncio.Task] = []
        self._closed = False
        # telemetry
        self._mavsdk_connected = False
        self._last_rx = -math.inf  # monotonic time of the last HEARTBEAT or telemetry
        self._last_pos_rx = -math.inf
        self._last_global_rx = -math.inf  # GLOBAL_POSITION_INT (MAVSDK's health flag for it follows the GPS bit)
        self._position = np.full(3, np.nan)
        self._velocity = np.full(3, np.nan)
        self._mode = AutopilotMode.UNKNOWN
        self._flight_mode_name = "UNKNOWN"
        self._armed = False
        self._in_air = False
        self._battery = float("nan")
        self._health = None
        self._was_connected = False
        # setpoints
        self._sp: tuple | None = None  # (v_ned, a_ned | None, yaw_ned_deg)
        self._streaming = False
        self._stream_since: float | None = None  # monotonic time streaming began
        self._last_push = -math.inf
        self.setpoints_sent = 0
        self.setpoint_errors = 0
        self.mocap_sent = 0
        self.mocap_errors = 0
        self.safe_setpoints = 0
        self.origin_sent = 0
        self._direct = None  # MavlinkDirect plugin: SET_GPS_GLOBAL_ORIGIN
        self._mocap_latency: deque[float] = deque(maxlen=1000)  # s, swarm clock: capture -> handed to MAVSDK
        # parameters: name -> (original value, kind) of what we changed
        self._changed: dict[str, tuple[float, str]] = {}

    # ------------------------------------------------------------ lifecycle
    async def connect(self, timeout: float) -> None:
        _import_mavsdk()
        from mavsdk.asyncio import ComponentType, Configuration, Mavsdk, MavsdkConnectionError
        from mavsdk.asyncio.plugins.action import ActionAsync
        from mavsdk.asyncio.plugins.param import ParamAsync
        from mavsdk.plugins.mocap import Mocap
        from mavsdk.plugins.offboard import Offboard
        from mavsdk.plugins.telemetry import Telemetry

        if self._closed:
            raise VehicleError("connect: this vehicle was closed (make a new one)")
        if self._mavsdk is not None:
            return
        _route_mavsdk_logs()
        config = Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER)
        self._mavsdk = Mavsdk(config)
        _PINNED[id(self)] = self._mavsdk
        try:
            await self._mavsdk.add_any_connection(self.connection)
        except MavsdkConnectionError as exc:
            await self._teardown()
            raise VehicleError(f"cannot open the MAVLink connection {self.connection}: {exc}") from None
        try:
            system = await asyncio.wait_for(self._mavsdk.first_autopilot(timeout_s=timeout), timeout + 5.0)
        except asyncio.TimeoutError:
            system = None
        if system is None:
            await self._teardown()
            raise VehicleError(f"no autopilot heard on {self.connection} within {timeout:g} s "
                               f"(is PX4 running and sending to this port?)")
        self._system = system
        self._raw = system._system  # the binding's plugins are built on it the same way
        self._telemetry = Telemetry(self._raw)
        self._offboard = Offboard(self._raw)
        self._mocap = Mocap(self._raw)
        try:
            from mavsdk.plugins.mavlink_direct import MavlinkDirect

            self._direct = MavlinkDirect(self._raw)
        except Exception as exc:  # pragma: no cover - an old binding: no EKF origin from us
            log.warning("agent %d: MAVSDK's MavlinkDirect is not available (%s): no EKF origin can be set",
                        self.agent_id, exc)
        self._action = ActionAsync(system)
        self._param = ParamAsync(system)
        self._subscribe()
        # No MAVSDK timesync (system.enable_timesync()): with it MAVSDK answers PX4's TIMESYNC requests,
        # PX4's timesync converges ~50 s later (500 answers at 10 Hz), and PX4 then takes each vision
        # message's time_usec as MAVSDK's autopilot time. EKF2 got stamps decades ahead, stopped all vision
        # fusion, and the local position went invalid 4 s later (SITL, all four instances). Without it PX4
        # stamps every vision message with its arrival time, which EKF2_EV_DELAY compensates.
        try:
            await self._apply_parameters()
        except VehicleError:
            await self._restore_parameters()
            await self._teardown()
            raise
        await self._set_global_position_rate()
        self._tasks = [asyncio.create_task(self._stream_loop(), name=f"mavsdk-stream-{self.agent_id}"),
                       asyncio.create_task(self._link_monitor(), name=f"mavsdk-link-{self.agent_id}")]
        if self.cfg.ekf_origin.mode == "auto" and self.cfg.mocap_forward != "none":
            self._tasks.append(asyncio.create_task(self._origin_monitor(), name=f"mavsdk-origin-{self.agent_id}"))
        log.info("agent %d: autopilot (system %d) on %s", self.agent_id, await system.get_system_id(),
                 self.connection)

    async def _set_global_position_rate(self) -> None:
        """GLOBAL_POSITION_INT at GLOBAL_POSITION_HZ: PX4's companion link sends it at 50 Hz, and each one
        is a Python callback here, though it only tells the origin monitor that EKF2 has a global
        position. Not fatal: at worst the daemon takes PX4's rate."""
        try:
            await asyncio.wait_for(asyncio.get_running_loop().run_in_executor(
                None, self._telemetry.set_rate_position, GLOBAL_POSITION_HZ), COMMAND_TIMEOUT)
        except Exception as exc:  # noqa: BLE001 - a refused or unanswered rate request is only a cost
            log.info("agent %d: GLOBAL_POSITION_INT rate not set (%s); it stays at the autopilot's", self.agent_id,
                     exc)

    def _subscribe(self) -> None:
        tel = self._telemetry

        def rx(pos: bool = False) -> None:
            now = time.monotonic()
            self._last_rx = now
            if pos:
                self._last_pos_rx = now

        def on_pv(pv, _ud) -> None:  # NED -> ENU: the axis swap is its own inverse
            p = enu_to_ned([pv.position.north_m, pv.position.east_m, pv.position.down_m])
            v = enu_to_ned([pv.velocity.north_m_s, pv.velocity.east_m_s, pv.velocity.down_m_s])
            with self._lock:
                self._position, self._velocity = p, v
                rx(True)

        def on_mode(fm, _ud) -> None:  # once per HEARTBEAT
            with self._lock:
                self._mode = autopilot_mode(fm)
                self._flight_mode_name = getattr(fm, "name", str(fm))
                rx()

        def on_armed(armed, _ud) -> None:  # once per HEARTBEAT
            with self._lock:
                self._armed = bool(armed)
                rx()

        def on_in_air(in_air, _ud) -> None:
            with self._lock:
                self._in_air = bool(in_air)

        def on_battery(b, _ud) -> None:
            pct = b.remaining_percent  # MAVSDK >= 2: percent, 0..100 (-1 or NaN: unknown)
            with self._lock:
                self._battery = pct / 100.0 if math.isfinite(pct) and pct >= 0 else float("nan")

        def on_global(pos, _ud) -> None:  # GLOBAL_POSITION_INT: PX4 sends it once EKF2 has a global position
            if math.isfinite(pos.latitude_deg) and math.isfinite(pos.longitude_deg):
                with self._lock:
                    self._last_global_rx = time.monotonic()

        def on_health(h, _ud) -> None:
            with self._lock:
                self._health = h

        def on_connected(connected, _ud=None) -> None:
            with self._lock:
                self._mavsdk_connected = bool(connected)

        tel.subscribe_position_velocity_ned(on_pv)
        tel.subscribe_flight_mode(on_mode)
        tel.subscribe_armed(on_armed)
        tel.subscribe_in_air(on_in_air)
        tel.subscribe_battery(on_battery)
        tel.subscribe_health(on_health)
        tel.subscribe_position(on_global)
        self._is_connected_sub = self._raw.subscribe_is_connected(on_connected)
        on_connected(self._raw.is_connected())
        if self._mavsdk_connected:
            self._last_rx = time.monotonic()  # first_autopilot just heard it

    async def close(self) -> None:
        """Stop streaming and the tasks, restore the parameters, release MAVSDK; never raises."""
        if self._closed:
            return
        self._closed = True
        try:
            self._stop_stream("closing")
            for t in self._tasks:
                t.cancel()
            for t in self._tasks:
                try:
                    await t
                except (asyncio.CancelledError, Exception):
                    pass
            self._tasks = []
            await self._restore_parameters()
        except Exception:  # pragma: no cover - close never raises
            log.exception("agent %d: error while closing the vehicle", self.agent_id)
        await self._teardown()

    async def _teardown(self) -> None:
        try:
            if self._raw is not None and self._is_connected_sub is not None:
                self._raw.unsubscribe_is_connected(self._is_connected_sub)
            with self._off_lock:
                plugins, self._offboard = [self._offboard], None
            plugins += [self._telemetry, self._mocap, self._direct]
            for p in plugins:
                if p is not None:
                    p.destroy()
            for p in (self._action, self._param):
                if p is not None:
                    p.destroy()
        except Exception:  # pragma: no cover
            log.exception("agent %d: error releasing MAVSDK plugins", self.agent_id)
        self._telemetry = self._mocap = self._action = self._param = self._direct = None
        self._is_connected_sub = None
        if self._raw is not None:
            try:
                self._raw.destroy()  # before the Mavsdk instance: MAVSDK aborts on a System outliving it
            except Exception:  # pragma: no cover
                log.exception("agent %d: error releasing the MAVSDK system", self.agent_id)
        if self._mavsdk is not None:
            try:
                self._mavsdk.destroy()
            except Exception:  # pragma: no cover
                log.exception("agent %d: error destroying MAVSDK", self.agent_id)
        self._mavsdk = self._system = self._raw = None
        _PINNED.pop(id(self), None)
        with self._lock:
            self._mavsdk_connected = False

    # ------------------------------------------------------------ telemetry
    def _link_ok(self) -> bool:
        return self._mavsdk_connected and time.monotonic() - self._last_rx <= LINK_TIMEOUT

    def state(self) -> VehicleState:
        with self._lock:
            connected = self._mavsdk is not None and self._link_ok()
            h = self._health
            health_ok = h is not None and bool(h.is_local_position_ok or self._position_fresh()) and \
                bool(h.is_gyrometer_calibration_ok) and bool(h.is_accelerometer_calibration_ok)
            detail = "" if connected else (
                "not connected" if self._mavsdk is None else
                f"no HEARTBEAT or telemetry for {time.monotonic() - self._last_rx:.1f} s")
            return VehicleState(
                time=self.clock(), connected=connected, armed=self._armed, in_air=self._in_air, mode=self._mode,
                position=self._position.copy(), velocity=self._velocity.copy(), battery=self._battery,
                health_ok=health_ok, detail=detail)

    def _position_fresh(self) -> bool:
        return time.monotonic() - self._last_pos_rx <= LOCAL_POSITION_FRESH and bool(np.all(np.isfinite(self._position)))

    @property
    def flight_mode_name(self) -> str:
        """MAVSDK's own name of the autopilot's flight mode (POSCTL, ALTCTL, ...)."""
        return self._flight_mode_name

    async def _link_monitor(self) -> None:
        """Log link changes; on loss stop streaming (PX4's offboard-loss failsafe must act,
        not MAVSDK re-sending a stale setpoint); streaming resumes with the next set_setpoint."""
        while True:
            ok = self._link_ok()
            if ok != self._was_connected:
                if ok:
                    log.info("agent %d: MAVLink link to the autopilot is up (%s)", self.agent_id, self.connection)
                else:
                    log.warning("agent %d: MAVLink link lost (%s): no HEARTBEAT or telemetry for %.1f s",
                                self.agent_id, self.connection, time.monotonic() - self._last_rx)
                    self._stop_stream("link lost")
                self._was_connected = ok
            await asyncio.sleep(0.1)

    # ------------------------------------------------------------ EKF origin
    def send_ekf_origin(self) -> bool:
        """SET_GPS_GLOBAL_ORIGIN with the configured origin (through MAVSDK's MavlinkDirect);
        True if it was handed to MAVSDK. Any thread, never raises."""
        import json

        o = self.cfg.ekf_origin
        direct, raw = self._direct, self._raw
        if direct is None or raw is None:
            return False
        try:
            from mavsdk.plugins.mavlink_direct import MavlinkMessage

            target = raw.get_system_id()
            fields = {"target_system": int(target), "latitude": int(round(o.latitude * 1e7)),
                      "longitude": int(round(o.longitude * 1e7)), "altitude": int(round(o.altitude * 1e3)),
                      "time_usec": int(self.clock() * 1e6)}
            direct.send_message(MavlinkMessage(message_name="SET_GPS_GLOBAL_ORIGIN", target_system_id=target,
                                               fields_json=json.dumps(fields)))
        except Exception as exc:
            log.warning("agent %d: EKF origin not sent: %s", self.agent_id, exc)
            return False
        self.origin_sent += 1
        return True

    async def _origin_monitor(self) -> None:
        """Without GNSS, EKF2 has a local position from vision but no global one, and PX4's own
        take-off, hold and land refuse to run. Once poses are forwarded and the local position has
        been valid for ``ekf_origin.delay`` (vision fusion has started; an origin sent before that
        gave a height hundreds of metres off on SITL), send the configured origin, and again every
        ORIGIN_RETRY s until EKF2 reports a global position (at most ORIGIN_ATTEMPTS times). Also
        reports, once, the measured mocap latency against EKF2_EV_DELAY: PX4 stamps a vision pose
        with its arrival time, so only EKF2_EV_DELAY compensates the latency."""
        o = self.cfg.ekf_origin
        local_since: float | None = None
        last_try = -math.inf
        attempts = 0
        reported = False
        while True:
            await asyncio.sleep(0.2)
            now = time.monotonic()
            with self._lock:
                h = self._health
            if not reported and len(self._mocap_latency) >= LATENCY_REPORT_AFTER:
                reported = True
                await self._report_mocap_latency()
            if attempts >= ORIGIN_ATTEMPTS:
                if reported:
                    return  # nothing left to do
                continue
            if h is None or self.mocap_sent == 0:
                continue
            if h.is_global_position_ok or now - self._last_global_rx < 1.0:
                if attempts:
                    log.info("agent %d: EKF2 has a global position (origin %.6f, %.6f, %.1f m)", self.agent_id,
                             o.latitude, o.longitude, o.altitude)
                    attempts = ORIGIN_ATTEMPTS  # done
                local_since = None
                continue
            if not h.is_local_position_ok:
                local_since = None
                continue
            local_since = now if local_since is None else local_since
            if now - local_since >= o.delay and now - last_try >= ORIGIN_RETRY:
                last_try = now
                attempts += 1
                if self.send_ekf_origin():
                    log.info("agent %d: EKF origin set to %.6f, %.6f, %.1f m (attempt %d): vision fused, "
                             "no global position", self.agent_id, o.latitude, o.longitude, o.altitude, attempts)
                if attempts >= ORIGIN_ATTEMPTS:
                    log.warning("agent %d: EKF2 still has no global position after %d origins: PX4's take-off, "
                                "hold and land may refuse (check EKF2_EV_CTRL, EKF2_HGT_REF)", self.agent_id, attempts)

    def mocap_latency(self) -> dict[str, float]:
        """Capture -> handed to MAVSDK (s, swarm clock) of the forwarded poses so far: p50, p95, n."""
        lat = np.asarray(self._mocap_latency, dtype=float)
        if lat.size == 0:
            return {"n": 0, "p50": math.nan, "p95": math.nan}
        return {"n": int(lat.size), "p50": float(np.percentile(lat, 50)), "p95": float(np.percentile(lat, 95))}

    async def _report_mocap_latency(self) -> None:
        m = self.mocap_latency()
        try:
            delay_ms, _ = await self._get_param("EKF2_EV_DELAY")
        except VehicleError:
            delay_ms = math.nan
        advice = recommended_ev_delay_ms(m["p50"])
        log.info("agent %d: mocap capture -> PX4 latency p50 %.1f ms, p95 %.1f ms; EKF2_EV_DELAY is %g ms%s",
                 self.agent_id, m["p50"] * 1e3, m["p95"] * 1e3, delay_ms,
                 "" if not math.isfinite(delay_ms) or abs(delay_ms - advice) <= 5.0 else
                 f" (PX4 stamps vision with its arrival time: set EKF2_EV_DELAY to about {advice:.0f} ms)")

    # ------------------------------------------------------------ checks
    async def wait_for_telemetry(self, timeout: float) -> bool:
        """Until the first health report and battery reading have arrived (True), or ``timeout`` s (False)."""
        end = time.monotonic() + timeout
        while True:
            with self._lock:
                if self._health is not None and math.isfinite(self._battery):
                    return True
            if time.monotonic() >= end:
                return False
            await asyncio.sleep(0.05)

    async def preflight(self) -> list[tuple[str, bool, str]]:
        """What matters before an offboard mocap flight: (name, ok, detail) per check.
        Reads PX4 parameters; never writes any."""
        self._require_link("preflight")
        report: list[tuple[str, bool, str]] = []
        await self.wait_for_telemetry(PREFLIGHT_WAIT)  # judge health and battery on telemetry, not on its absence
        with self._lock:
            h = self._health
            fresh = self._position_fresh()
            battery = self._battery
        lp_ok = bool(h is not None and h.is_local_position_ok)
        report.append(("local position", lp_ok or fresh,
                       "valid" + (" (health)" if lp_ok else "") + (" (LOCAL_POSITION_NED streaming)" if fresh else "")
                       if (lp_ok or fresh) else "no valid local position (is mocap reaching EKF2?)"))
        report.append(("battery", math.isfinite(battery) and battery >= BATTERY_MIN,
                       f"{battery * 100:.0f} %" if math.isfinite(battery) else "no battery telemetry"))
        armable = bool(h is not None and h.is_armable)
        report.append(("armable", armable, "pre-arm checks pass" if armable else
                       ("no health report yet" if h is None else "pre-arm checks fail")))
        for name in PREFLIGHT_PARAMETERS:
            try:
                value, _kind = await self._get_param(name)
            except VehicleError as exc:
                report.append((name, False, str(exc)))
                continue
            ok, detail = check_parameter(name, value)
            report.append((name, ok, detail))
        return report

    # ------------------------------------------------------------ parameters
    async def _get_param(self, name: str) -> tuple[float, str]:
        from mavsdk.plugins.param import ParamError, ParamResult

        try:
            return float(await asyncio.wait_for(self._param.get_param_int(name), PARAM_TIMEOUT)), "int"
        except ParamError as exc:
            if exc.result not in (ParamResult.WRONG_TYPE, ParamResult.TYPE_MISMATCH):
                raise VehicleError(f"cannot read parameter {name}: {exc.result.name}") from None
        except asyncio.TimeoutError:
            raise VehicleError(f"cannot read parameter {name}: no answer in {PARAM_TIMEOUT:g} s") from None
        try:
            return float(await asyncio.wait_for(self._param.get_param_float(name), PARAM_TIMEOUT)), "float"
        except ParamError as exc:
            raise VehicleError(f"cannot read parameter {name}: {exc.result.name}") from None
        except asyncio.TimeoutError:
            raise VehicleError(f"cannot read parameter {name}: no answer in {PARAM_TIMEOUT:g} s") from None

    async def _set_param(self, name: str, value: float, kind: str) -> None:
        from mavsdk.plugins.param import ParamError

        try:
            if kind == "int":
                if value != int(value):
                    raise VehicleError(f"parameter {name} is an integer, cannot set it to {value:g}")
                await asyncio.wait_for(self._param.set_param_int(name, int(value)), PARAM_TIMEOUT)
            else:
                await asyncio.wait_for(self._param.set_param_float(name, float(value)), PARAM_TIMEOUT)
        except ParamError as exc:
            raise VehicleError(f"cannot set parameter {name} to {value:g}: {exc.result.name}") from None
        except asyncio.TimeoutError:
            raise VehicleError(f"cannot set parameter {name} to {value:g}: no answer in {PARAM_TIMEOUT:g} s") from None

    async def _change_param(self, name: str, value: float) -> None:
        """Set a parameter if it differs, remembering its first original value for close()."""
        current, kind = await self._get_param(name)
        if abs(current - value) <= 1e-6 * max(1.0, abs(value)):
            return
        await self._set_param(name, value, kind)
        self._changed.setdefault(name, (current, kind))
        log.info("agent %d: PX4 parameter %s: %g -> %g (restored at exit)", self.agent_id, name, current, value)

    async def _apply_parameters(self) -> None:
        for name, value in self.cfg.set_parameters.items():
            await self._change_param(name, float(value))

    async def _restore_parameters(self) -> None:
        for name, (value, kind) in reversed(list(self._changed.items())):
            try:
                await self._set_param(name, value, kind)
                log.info("agent %d: PX4 parameter %s restored to %g", self.agent_id, name, value)
                del self._changed[name]
            except Exception as exc:
                log.error("agent %d: could not restore PX4 parameter %s to %g: %s", self.agent_id, name, value, exc)

    # ------------------------------------------------------------ commands
    def _require_link(self, what: str) -> None:
        if self._mavsdk is None:
            raise VehicleError(f"{what}: not connected (call connect first)")
        if not self._link_ok():
            raise VehicleError(f"{what}: no link to the autopilot on {self.connection}")

    async def _action_call(self, what: str, coro) -> None:
        from mavsdk.plugins.action import ActionError

        try:
            await asyncio.wait_for(coro, COMMAND_TIMEOUT)
        except ActionError as exc:
            raise VehicleError(f"{what} refused by the autopilot: {exc.result.name}") from None
        except asyncio.TimeoutError:
            raise VehicleError(f"{what}: no answer from the autopilot in {COMMAND_TIMEOUT:g} s") from None

    async def arm(self) -> None:
        self._require_link("arm")
        await self._action_call("arm", self._action.arm())

    async def takeoff(self, altitude: float) -> None:
        """Set the takeoff height (PX4's MIS_TAKEOFF_ALT, restored in close) and take off."""
        self._require_link("takeoff")
        if not altitude > 0:
            raise VehicleError(f"takeoff: altitude must be > 0 m, got {altitude}")
        try:
            await self._change_param(TAKEOFF_ALT_PARAM, float(altitude))
        except VehicleError as exc:
            raise VehicleError(f"takeoff: cannot set the takeoff altitude: {exc}") from None
        await self._action_call("takeoff", self._action.takeoff())

    async def hold(self) -> None:
        self._require_link("hold")
        await self._action_call("hold", self._action.hold())
        self._stop_stream("hold")

    async def land(self) -> None:
        self._require_link("land")
        await self._action_call("land", self._action.land())
        self._stop_stream("land")

    async def wait_landed(self, timeout: float) -> None:
        """Until the autopilot reports on the ground and disarmed; VehicleError after ``timeout`` s."""
        end = time.monotonic() + timeout
        while True:
            s = self.state()
            if s.connected and not s.in_air and not s.armed:
                return
            if time.monotonic() > end:
                raise VehicleError(f"not landed and disarmed after {timeout:g} s "
                                   f"(in air: {s.in_air}, armed: {s.armed}, mode: {s.mode.value})")
            await asyncio.sleep(0.05)

    async def kill(self) -> None:
        """Motors off now (MAVSDK kill = forced disarm); flight termination if that is refused."""
        if self._mavsdk is None:
            raise VehicleError("kill: not connected")
        self._stop_stream("kill")
        try:
            await self._action_call("kill", self._action.kill())
        except VehicleError as exc:
            log.error("agent %d: %s; trying flight termination", self.agent_id, exc)
            await self._action_call("terminate", self._action.terminate())

    # ------------------------------------------------------------ setpoints
    def set_setpoint(self, velocity, acceleration, yaw_deg: float) -> None:
        """Latest ENU velocity / acceleration feed-forward: sent at once (one queued MAVLink
        message: non-blocking, any thread), then re-sent at 20 Hz until the next call. A caller
        at 20 Hz thus gets every call sent, plus MAVSDK's re-send when a call comes more than
        50 ms after the previous one (20 to 40 Hz on the wire)."""
        v = np.asarray(velocity, dtype=float).reshape(3)
        a = None if acceleration is None or self.cfg.setpoint_mode == "velocity" else \
            np.asarray(acceleration, dtype=float).reshape(3)
        if not np.all(np.isfinite(v)) or (a is not None and not np.all(np.isfinite(a))) or not math.isfinite(yaw_deg):
            log.error("agent %d: non-finite setpoint dropped: v=%s a=%s yaw=%s", self.agent_id, v, a, yaw_deg)
            return
        sp = (enu_to_ned(v), None if a is None else enu_to_ned(a), enu_yaw_to_ned_deg(yaw_deg))
        with self._off_lock:
            self._sp = sp
        if self._mavsdk is None or not self._link_ok():
            return  # lost on the way, as over a dead link; streaming resumes when it is back
        with self._off_lock:
            if not self._streaming:
                self._streaming, self._stream_since = True, time.monotonic()
            self._push_locked()

    def safe_setpoint_threadsafe(self) -> None:
        """Zero velocity, zero feed-forward, sent now from the calling (watchdog) thread.

        MAVSDK's offboard calls are plain C calls into the MAVSDK core (a mutex and
        a queued message; the C++ core's own threads send it and re-send it at
        20 Hz), so this works while the event loop is stalled: it needs no event
        loop, only the GIL for a few microseconds. Limits: a loop stalled inside a
        C extension that holds the GIL (rare) delays it until that call returns; a
        dead link or process loses it like any setpoint (PX4's COM_OF_LOSS_T
        failsafe then acts). ``asyncio.run_coroutine_threadsafe`` would not work: it
        needs the stalled loop. A second MAVLink channel (pymavlink) would not work
        on a serial link MAVSDK already owns. Only acts while setpoints are being
        streamed: it never starts a stream nobody asked for.
        """
        with self._off_lock:
            if not self._streaming or self._sp is None:
                return
            _v, a, yaw = self._sp
            self._sp = (np.zeros(3), None if a is None else np.zeros(3), yaw)
            self.safe_setpoints += 1
            self._push_locked()

    def _push_locked(self) -> bool:
        """Send the latest setpoint through MAVSDK; the caller holds ``_off_lock``."""
        from mavsdk.plugins.offboard import AccelerationNed, OffboardError, PositionNedYaw, VelocityNedYaw

        off, sp = self._offboard, self._sp
        if off is None or sp is None:
            return False
        v, a, yaw = sp
        try:
            vel = VelocityNedYaw(float(v[0]), float(v[1]), float(v[2]), float(yaw))
            if a is None:
                off.set_velocity_ned(vel)
            else:
                off.set_position_velocity_acceleration_ned(
                    PositionNedYaw(math.nan, math.nan, math.nan, float(yaw)), vel,
                    AccelerationNed(float(a[0]), float(a[1]), float(a[2])))
        except (OffboardError, RuntimeError) as exc:
            self.setpoint_errors += 1
            if self.setpoint_errors in (1, 10, 100) or self.setpoint_errors % 1000 == 0:
                log.warning("agent %d: setpoint not sent (%d so far): %s", self.agent_id, self.setpoint_errors, exc)
            return False
        self._last_push = time.monotonic()
        self.setpoints_sent += 1
        return True

    async def _stream_loop(self) -> None:
        """Keep the 20 Hz stream alive. MAVSDK re-sends the last setpoint every 50 ms by itself
        (from its own thread, also while this loop stalls) until a non-OFFBOARD heartbeat
        stops it (before start(), or after a mode change); then we hand it the setpoint again."""
        period = 1.0 / STREAM_HZ
        next_t = time.monotonic()
        while True:
            next_t += period
            now = time.monotonic()
            if next_t < now - period:  # fell behind (a stalled loop): don't burst
                next_t = now
            with self._off_lock:
                off = self._offboard
                if self._streaming and off is not None:
                    try:
                        active = off.is_active()
                    except RuntimeError:  # replaced meanwhile
                        active = True
                    if not active or now - self._last_push > 1.0:
                        self._push_locked()
            await asyncio.sleep(max(0.0, next_t - time.monotonic()))

    def _stop_stream(self, why: str) -> None:
        """No more setpoints from us or from MAVSDK's own 20 Hz re-send, without a mode
        change: the Offboard plugin is replaced by a fresh one (its deinit ends the re-send)."""
        from mavsdk.plugins.offboard import Offboard

        with self._off_lock:
            was = self._streaming
            self._streaming, self._stream_since, self._sp = False, None, None
            old, self._offboard = self._offboard, None
            if old is not None:
                try:
                    old.destroy()
                except Exception:  # pragma: no cover
                    log.exception("agent %d: error releasing the offboard plugin", self.agent_id)
                if self._raw is not None and not self._closed:
                    try:
                        self._offboard = Offboard(self._raw)
                    except Exception:  # pragma: no cover
                        log.exception("agent %d: cannot re-create the offboard plugin", self.agent_id)
        if was:
            log.info("agent %d: setpoint streaming stopped (%s)", self.agent_id, why)

    @property
    def streaming(self) -> bool:
        return self._streaming

    async def start_offboard(self) -> None:
        """OFFBOARD after >= 1 s of streamed setpoints (a zero-velocity hold is streamed if the
        caller streamed none); retried cfg.offboard_retries times; VehicleError with MAVSDK's result."""
        from mavsdk.plugins.offboard import OffboardError

        self._require_link("offboard")
        with self._off_lock:
            streaming, since = self._streaming, self._stream_since
        if not streaming:
            log.info("agent %d: no setpoints streamed yet: streaming a zero-velocity hold before OFFBOARD",
                     self.agent_id)
            self.set_setpoint(np.zeros(3), np.zeros(3), self.cfg.yaw_deg)
            since = time.monotonic()
        wait = PRESTREAM - (time.monotonic() - (since if since is not None else time.monotonic()))
        if wait > 0:
            await asyncio.sleep(wait)
        attempts = self.cfg.offboard_retries + 1
        last = "no attempt"
        loop = asyncio.get_running_loop()
        for attempt in range(attempts):
            self._require_link("offboard")
            with self._off_lock:
                off = self._offboard
                if not self._streaming or off is None:
                    raise VehicleError("offboard: setpoint streaming stopped while switching")
                self._push_locked()  # MAVSDK refuses start() without a current setpoint
            try:
                await asyncio.wait_for(loop.run_in_executor(None, off.start), COMMAND_TIMEOUT)
                log.info("agent %d: OFFBOARD started", self.agent_id)
                return
            except OffboardError as exc:
                last = str(exc)
            except RuntimeError as exc:  # the plugin was replaced meanwhile
                last = str(exc)
            except asyncio.TimeoutError:
                last = f"no answer in {COMMAND_TIMEOUT:g} s"
            log.warning("agent %d: OFFBOARD attempt %d/%d refused: %s", self.agent_id, attempt + 1, attempts, last)
            if attempt + 1 < attempts:
                await asyncio.sleep(0.2)
        raise VehicleError(f"offboard refused by the autopilot on {self.connection} after {attempts} "
                           f"attempt{'s' * (attempts > 1)}: {last}")

    async def stop_offboard(self) -> None:
        """Stop streaming setpoints WITHOUT a mode change (a pilot who took over keeps control;
        if PX4 is still in OFFBOARD its offboard-loss failsafe acts after COM_OF_LOSS_T)."""
        self._stop_stream("stop_offboard")

    async def exit_offboard_to_hold(self) -> None:
        """Stop streaming and switch PX4 to Hold (MAVSDK's Offboard.stop()): only on request."""
        from mavsdk.plugins.offboard import OffboardError

        self._require_link("exit offboard")
        with self._off_lock:
            off = self._offboard
        if off is None:
            raise VehicleError("exit offboard: not connected")
        try:
            await asyncio.wait_for(asyncio.get_running_loop().run_in_executor(None, off.stop), COMMAND_TIMEOUT)
        except OffboardError as exc:
            raise VehicleError(f"exit offboard to hold refused by the autopilot: {exc}") from None
        except asyncio.TimeoutError:
            raise VehicleError(f"exit offboard to hold: no answer in {COMMAND_TIMEOUT:g} s") from None
        finally:
            self._stop_stream("exit offboard to hold")

    # ------------------------------------------------------------ mocap
    def forward_mocap(self, pose: Pose, velocity=None) -> bool:
        """Send one mocap pose to PX4 (cfg.mocap_forward: ODOMETRY, VISION_POSITION_ESTIMATE, ODOMETRY
        in LOCAL_NED with the mocap ``velocity`` (ENU m/s) or nothing). Non-blocking, any thread, never
        raises; True if it was handed to MAVSDK."""
        mode = self.cfg.mocap_forward
        if mode == "none" or self._mocap is None:
            return False
        try:
            p_ned, q_ned = enu_pose_to_ned(pose.position, pose.quaternion)
        except ValueError as exc:
            self.mocap_errors += 1
            log.warning("agent %d: mocap pose not forwarded: %s", self.agent_id, exc)
            return False
        if mode == "vision_odometry":
            return self._forward_odometry_ned(pose, p_ned, q_ned, velocity)
        from mavsdk.plugins.mocap import (AngleBody, AngularVelocityBody, Covariance, MocapError, Odometry,
                                          PositionBody, Quaternion, SpeedBody, VisionPositionEstimate)

        t_us = self._monotonic_us(pose.meas_time)
        nan = math.nan
        try:
            if mode == "odometry":
                if pose.velocity is not None and np.all(np.isfinite(pose.velocity)):
                    v_frd = quat_to_matrix(q_ned).T @ enu_to_ned(pose.velocity)  # world -> body FRD
                else:
                    v_frd = np.full(3, nan)
                self._mocap.set_odometry(Odometry(
                    time_usec=t_us, frame_id=Odometry.MavFrame.LOCAL_FRD,
                    position_body=PositionBody(*map(float, p_ned)),
                    q=Quaternion(*map(float, q_ned)),
                    speed_body=SpeedBody(*map(float, v_frd)),
                    angular_velocity_body=AngularVelocityBody(nan, nan, nan),
                    pose_covariance=Covariance([nan]), velocity_covariance=Covariance([nan]),
                    reset_counter=0, estimator_type=Odometry.MavEstimatorType.VISION, quality_percent=100))
            else:
                roll, pitch, yaw = quat_to_euler(q_ned)
                self._mocap.set_vision_position_estimate(VisionPositionEstimate(
                    time_usec=t_us, position_body=PositionBody(*map(float, p_ned)),
                    angle_body=AngleBody(roll, pitch, yaw), pose_covariance=Covariance([nan]), reset_counter=0))
        except (MocapError, RuntimeError) as exc:
            return self._mocap_failed(exc)
        return self._mocap_done(pose)

    def _mocap_failed(self, exc: Exception) -> bool:
        """Count a pose MAVSDK refused; log the 1st, 10th, 100th and every 1000th. False."""
        self.mocap_errors += 1
        if self.mocap_errors in (1, 10, 100) or self.mocap_errors % 1000 == 0:
            log.warning("agent %d: mocap not forwarded (%d so far): %s", self.agent_id, self.mocap_errors, exc)
        return False

    def _mocap_done(self, pose: Pose) -> bool:
        """Count a pose handed to MAVSDK and its capture -> send latency. True."""
        self.mocap_sent += 1
        if pose.meas_time > 0:
            self._mocap_latency.append(self.clock() - pose.meas_time)
        return True

    def _monotonic_us(self, meas_time: float) -> int:
        """A capture time (swarm clock) as MAVSDK's Mocap plugin reads time_usec: microseconds of this
        computer's monotonic clock (std::chrono::steady_clock, CLOCK_MONOTONIC), which it shifts by its
        timesync offset (none here, see connect). PX4 uses the arrival time on this link instead."""
        if not meas_time > 0:
            return 0
        return max(1, int(round((meas_time - self.clock() + time.monotonic()) * 1e6)))

    def _forward_odometry_ned(self, pose: Pose, p_ned: np.ndarray, q_ned: np.ndarray, velocity) -> bool:
        """ODOMETRY in MAV_FRAME_LOCAL_NED, velocity too (child frame LOCAL_NED), estimator VISION,
        through MavlinkDirect: PX4 v1.16 publishes it as vehicle_visual_odometry with a NED pose and
        velocity frame, which EKF2 fuses as vision position, yaw and (EKF2_EV_CTRL bit 2) velocity, and
        aligns its heading from as with VISION_POSITION_ESTIMATE. MAVSDK's Mocap plugin cannot send
        this frame (its MOCAP_NED is a frame PX4 drops). Variances are left to EKF2_EVP_NOISE,
        EKF2_EVV_NOISE and EKF2_EVA_NOISE (null in the JSON is NaN on the wire). One message carries
        the whole pose: vision split over two messages makes EKF2 stop and restart (and reset) each
        fusion on every other sample."""
        import json

        direct, raw = self._direct, self._raw
        if direct is None or raw is None:
            return False
        v = pose.velocity if pose.velocity is not None else velocity
        v_ned = enu_to_ned(v) if v is not None and np.all(np.isfinite(v)) else None
        fields = {"time_usec": self._monotonic_us(pose.meas_time),
                  "frame_id": 1, "child_frame_id": 1,  # MAV_FRAME_LOCAL_NED for the pose and the velocity
                  "x": float(p_ned[0]), "y": float(p_ned[1]), "z": float(p_ned[2]),
                  "q": [float(c) for c in q_ned],  # unit norm (enu_pose_to_ned), as PX4 checks to 1e-5
                  "vx": None, "vy": None, "vz": None, "rollspeed": None, "pitchspeed": None, "yawspeed": None,
                  "pose_covariance": [None] * 21, "velocity_covariance": [None] * 21,
                  "reset_counter": 0, "estimator_type": 1, "quality": 100}  # MAV_ESTIMATOR_TYPE_VISION
        if v_ned is not None:
            fields.update(vx=float(v_ned[0]), vy=float(v_ned[1]), vz=float(v_ned[2]))
        try:
            from mavsdk.plugins.mavlink_direct import MavlinkMessage

            target = raw.get_system_id()
            direct.send_message(MavlinkMessage(message_name="ODOMETRY", target_system_id=target,
                                               fields_json=json.dumps(fields)))
        except Exception as exc:
            return self._mocap_failed(exc)
        return self._mocap_done(pose)


# ------------------------------------------------------------- MAVSDK's log

_logs_routed = False


def _route_mavsdk_logs() -> None:
    """MAVSDK's own log lines go to the ``companion.vehicle.mavsdk.core`` logger (once per process)."""
    global _logs_routed
    if _logs_routed:
        return
    try:
        from mavsdk import LogLevel, log_subscribe
    except ImportError:  # pragma: no cover
        return
    core = logging.getLogger("companion.vehicle.mavsdk.core")
    levels = {LogLevel.DEBUG: logging.DEBUG, LogLevel.INFO: logging.INFO, LogLevel.WARN: logging.WARNING,
              LogLevel.ERROR: logging.ERROR}

    def handler(level, message, file, line) -> bool:
        lv = levels.get(level, logging.INFO)
        if core.isEnabledFor(lv):
            core.log(lv, "%s", message)
        return True  # handled: not printed by MAVSDK as well

    log_subscribe(handler)
    _logs_routed = True
