"""A pymavlink program that behaves like PX4 v1.16 towards MAVSDK.

One :class:`PX4StandIn` is one PX4 SITL instance as MAVSDK sees it: the
same port scheme (instance ``i`` is system id ``1 + i``, sends to UDP
``127.0.0.1:14540 + i`` and binds ``18570 + i`` or an ephemeral port), the
same connection handshake (AUTOPILOT_VERSION, REQUEST_MESSAGE,
SET_MESSAGE_INTERVAL, parameters, PING, TIMESYNC), the same HEARTBEAT
mode encoding (``px4_custom_mode.h``), the same telemetry MAVSDK's health
and position plugins read, and the same command semantics for arming,
takeoff, land, mode switches, flight termination and OFFBOARD (including
the offboard-loss failsafe). Behind it a plant from
:mod:`sim_harness.plants` is stepped in real time at 100 Hz.

Use it in-process::

    with PX4StandIn(instance=0) as px4:     # start() / stop()
        ...                                  # MAVSDK: udpin://0.0.0.0:14540
        px4.pilot_mode_switch("POSCTL")
        px4.setpoints[-1].velocity

or as a program: ``python -m sim_harness.px4_standin --instance 0
[--plant realistic|ideal]`` (exits 0 on SIGTERM / SIGINT).

docs/px4_standin.md lists which PX4 source each behaviour mirrors and what
is left out.
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import signal
import socket
import struct
import sys
import threading
import time
import zlib
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402
from pymavlink.generator.mavcrc import x25crc  # noqa: E402

from sim_harness.plants import GRAVITY, Multirotor, MultirotorParams  # noqa: E402

__all__ = [
    "PX4StandIn",
    "Setpoint",
    "CommandRecord",
    "NAV_STATES",
    "custom_mode_of",
    "nav_state_of_custom_mode",
    "PARAM_DEFAULTS",
    "main",
]

_log = logging.getLogger("sim_harness.px4_standin")

# --------------------------------------------------------------------------
# PX4 constants (src/modules/commander/px4_custom_mode.h, v1.16)
# --------------------------------------------------------------------------

MAIN_MANUAL = 1
MAIN_ALTCTL = 2
MAIN_POSCTL = 3
MAIN_AUTO = 4
MAIN_ACRO = 5
MAIN_OFFBOARD = 6
MAIN_STABILIZED = 7
MAIN_RATTITUDE_LEGACY = 8
MAIN_SIMPLE = 9
MAIN_TERMINATION = 10

SUB_AUTO_READY = 1
SUB_AUTO_TAKEOFF = 2
SUB_AUTO_LOITER = 3
SUB_AUTO_MISSION = 4
SUB_AUTO_RTL = 5
SUB_AUTO_LAND = 6
SUB_AUTO_FOLLOW_TARGET = 8
SUB_AUTO_PRECLAND = 9
SUB_POSCTL_POSCTL = 0
SUB_POSCTL_ORBIT = 1

#: nav_state name (vehicle_status NAVIGATION_STATE_*) -> (main mode, sub mode), as get_px4_custom_mode().
NAV_STATES: dict[str, tuple[int, int]] = {
    "MANUAL": (MAIN_MANUAL, 0),
    "ALTCTL": (MAIN_ALTCTL, 0),
    "POSCTL": (MAIN_POSCTL, SUB_POSCTL_POSCTL),
    "ORBIT": (MAIN_POSCTL, SUB_POSCTL_ORBIT),
    "AUTO_MISSION": (MAIN_AUTO, SUB_AUTO_MISSION),
    "AUTO_LOITER": (MAIN_AUTO, SUB_AUTO_LOITER),
    "AUTO_RTL": (MAIN_AUTO, SUB_AUTO_RTL),
    "AUTO_TAKEOFF": (MAIN_AUTO, SUB_AUTO_TAKEOFF),
    "AUTO_LAND": (MAIN_AUTO, SUB_AUTO_LAND),
    "AUTO_FOLLOW_TARGET": (MAIN_AUTO, SUB_AUTO_FOLLOW_TARGET),
    "AUTO_PRECLAND": (MAIN_AUTO, SUB_AUTO_PRECLAND),
    "DESCEND": (MAIN_AUTO, SUB_AUTO_LAND),
    "ACRO": (MAIN_ACRO, 0),
    "OFFBOARD": (MAIN_OFFBOARD, 0),
    "STAB": (MAIN_STABILIZED, 0),
    "TERMINATION": (MAIN_TERMINATION, 0),
}

_MANUAL_MODES = frozenset({"MANUAL", "ALTCTL", "POSCTL", "ACRO", "STAB"})  # mode_req_manual_control
_PREVENT_ARMING = frozenset({"AUTO_RTL", "AUTO_LAND", "DESCEND", "TERMINATION", "AUTO_FOLLOW_TARGET", "AUTO_PRECLAND", "ORBIT"})
_AUTO_MODES = frozenset({"AUTO_MISSION", "AUTO_LOITER", "AUTO_RTL", "AUTO_TAKEOFF", "AUTO_LAND", "AUTO_FOLLOW_TARGET", "AUTO_PRECLAND", "DESCEND", "ORBIT"})

# aliases accepted by pilot_mode_switch() / set_mode()
_MODE_ALIASES = {
    "POSITION": "POSCTL",
    "ALTITUDE": "ALTCTL",
    "STABILIZED": "STAB",
    "HOLD": "AUTO_LOITER",
    "LOITER": "AUTO_LOITER",
    "LAND": "AUTO_LAND",
    "TAKEOFF": "AUTO_TAKEOFF",
    "RTL": "AUTO_RTL",
    "RETURN": "AUTO_RTL",
    "MISSION": "AUTO_MISSION",
}


def custom_mode_of(nav_state: str) -> int:
    """HEARTBEAT custom_mode of a nav_state: union px4_custom_mode {reserved u16; main u8; sub u8}."""
    main_mode, sub_mode = NAV_STATES[nav_state]
    return (main_mode << 16) | (sub_mode << 24)


def nav_state_of_custom_mode(custom_mode: int) -> str | None:
    """Inverse of :func:`custom_mode_of` (DESCEND decodes as AUTO_LAND); None if unknown."""
    main_mode = (custom_mode >> 16) & 0xFF
    sub_mode = (custom_mode >> 24) & 0xFF
    for name, (m, s) in NAV_STATES.items():
        if name == "DESCEND":
            continue
        if m == main_mode and (s == sub_mode or m not in (MAIN_AUTO, MAIN_POSCTL)):
            return name
    return None


def _nav_state_from_set_mode(base_mode: float, main_mode: float, sub_mode: float) -> tuple[str | None, str]:
    """Commander::handle_command VEHICLE_CMD_DO_SET_MODE: (desired nav_state or None, reason)."""
    base = int(base_mode + 0.5) if math.isfinite(base_mode) else 0
    main_m = int(main_mode + 0.5) if math.isfinite(main_mode) else 0
    sub_m = int(sub_mode + 0.5) if math.isfinite(sub_mode) else 0
    if base & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
        if main_m == MAIN_MANUAL:
            return "MANUAL", ""
        if main_m == MAIN_ALTCTL:
            return "ALTCTL", ""
        if main_m == MAIN_POSCTL:
            return ("ORBIT" if sub_m == SUB_POSCTL_ORBIT else "POSCTL"), ""
        if main_m == MAIN_AUTO:
            if sub_m <= 0:
                return "AUTO_MISSION", ""
            return {
                SUB_AUTO_LOITER: ("AUTO_LOITER", ""),
                SUB_AUTO_MISSION: ("AUTO_MISSION", ""),
                SUB_AUTO_RTL: ("AUTO_RTL", ""),
                SUB_AUTO_TAKEOFF: ("AUTO_TAKEOFF", ""),
                SUB_AUTO_LAND: ("AUTO_LAND", ""),
                SUB_AUTO_FOLLOW_TARGET: ("AUTO_FOLLOW_TARGET", ""),
                SUB_AUTO_PRECLAND: ("AUTO_PRECLAND", ""),
            }.get(sub_m, (None, "Unsupported auto mode"))
        if main_m == MAIN_ACRO:
            return "ACRO", ""
        if main_m == MAIN_STABILIZED:
            return "STAB", ""
        if main_m == MAIN_OFFBOARD:
            return "OFFBOARD", ""
        return None, f"unsupported main mode {main_m}"
    # use base mode
    if base & mavlink.MAV_MODE_FLAG_AUTO_ENABLED:
        return "AUTO_MISSION", ""
    if base & mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED:
        if base & mavlink.MAV_MODE_FLAG_GUIDED_ENABLED:
            return "POSCTL", ""
        if base & mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED:
            return "STAB", ""
        return "MANUAL", ""
    return None, "no mode"


def _base_mode_flags(nav_state: str, armed: bool) -> int:
    """get_mavlink_navigation_mode() (mavlink module) for a rotary-wing vehicle."""
    f = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    if armed:
        f |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    manual = mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
    stab = mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
    guided = mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
    auto = mavlink.MAV_MODE_FLAG_AUTO_ENABLED
    if nav_state in ("MANUAL", "STAB", "ALTCTL"):
        f |= manual | stab
    elif nav_state == "ACRO":
        f |= manual
    elif nav_state in ("POSCTL", "ORBIT"):
        f |= manual | stab | guided
    elif nav_state in _AUTO_MODES or nav_state == "OFFBOARD":
        f |= auto | stab | guided
    return f


# --------------------------------------------------------------------------
# Parameters (names, types and defaults as PX4 v1.16 declares them)
# --------------------------------------------------------------------------

_I = mavlink.MAV_PARAM_TYPE_INT32
_F = mavlink.MAV_PARAM_TYPE_REAL32

#: name -> (MAV_PARAM_TYPE, default). Source yaml file in PX4 named in docs/px4_standin.md.
PARAM_DEFAULTS: dict[str, tuple[int, float]] = {
    # ekf2 (params_external_vision.yaml, params_height.yaml)
    "EKF2_EV_CTRL": (_I, 0),
    "EKF2_EV_DELAY": (_F, 0.0),
    "EKF2_HGT_REF": (_I, 1),
    # commander (commander_params.yaml)
    "COM_OF_LOSS_T": (_F, 1.0),
    "COM_OBL_RC_ACT": (_I, 0),
    "COM_RC_IN_MODE": (_I, 3),
    "COM_DISARM_LAND": (_F, 2.0),
    "COM_DISARM_PRFLT": (_F, 10.0),
    "COM_FAIL_ACT_T": (_F, 5.0),
    "COM_RCL_EXCEPT": (_I, 0),
    "COM_DL_LOSS_T": (_I, 10),
    "COM_ARM_WO_GPS": (_I, 1),
    "NAV_RCL_ACT": (_I, 2),
    "NAV_DLL_ACT": (_I, 0),
    # navigator
    "MIS_TAKEOFF_ALT": (_F, 2.5),
    "NAV_MC_ALT_RAD": (_F, 0.8),
    "NAV_ACC_RAD": (_F, 2.0),
    "RTL_RETURN_ALT": (_F, 60.0),
    "RTL_DESCEND_ALT": (_F, 30.0),
    "RTL_MIN_DIST": (_F, 10.0),
    "RTL_CONE_ANG": (_I, 45),
    # mc_pos_control gains / limits
    "MPC_XY_P": (_F, 0.95),
    "MPC_Z_P": (_F, 1.0),
    "MPC_XY_VEL_P_ACC": (_F, 1.8),
    "MPC_XY_VEL_I_ACC": (_F, 0.4),
    "MPC_XY_VEL_D_ACC": (_F, 0.2),
    "MPC_Z_VEL_P_ACC": (_F, 4.0),
    "MPC_Z_VEL_I_ACC": (_F, 2.0),
    "MPC_Z_VEL_D_ACC": (_F, 0.0),
    "MPC_XY_VEL_MAX": (_F, 12.0),
    "MPC_XY_CRUISE": (_F, 5.0),
    "MPC_Z_VEL_MAX_UP": (_F, 3.0),
    "MPC_Z_VEL_MAX_DN": (_F, 1.5),
    "MPC_Z_V_AUTO_UP": (_F, 3.0),
    "MPC_Z_V_AUTO_DN": (_F, 1.5),
    "MPC_TKO_SPEED": (_F, 1.5),
    "MPC_LAND_SPEED": (_F, 0.7),
    "MPC_TILTMAX_AIR": (_F, 45.0),
    "MPC_THR_HOVER": (_F, 0.5),
    "MPC_YAWRAUTO_MAX": (_F, 45.0),
    # land detector
    "LNDMC_TRIG_TIME": (_F, 1.0),
    # mavlink / system
    "MAV_SYS_ID": (_I, 1),
    "MAV_COMP_ID": (_I, 1),
    "SYS_AUTOSTART": (_I, 4001),
}

_PLANT_PARAMS = {
    "MPC_XY_VEL_P_ACC": "vel_p_acc",
    "MPC_XY_VEL_I_ACC": "vel_i_acc",
    "MPC_XY_VEL_D_ACC": "vel_d_acc",
    "MPC_Z_VEL_P_ACC": "z_vel_p_acc",
    "MPC_Z_VEL_I_ACC": "z_vel_i_acc",
    "MPC_Z_VEL_D_ACC": "z_vel_d_acc",
    "MPC_XY_VEL_MAX": "vel_max",
    "MPC_Z_VEL_MAX_UP": "z_vel_max_up",
    "MPC_Z_VEL_MAX_DN": "z_vel_max_dn",
    "MPC_TILTMAX_AIR": "tilt_max_deg",
    "MPC_THR_HOVER": "hover_thrust",
}


def _encode_param(ptype: int, value: float) -> float:
    """PX4 sends parameters byte-wise (MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE): int32 bits in the float field."""
    if ptype == _I:
        return struct.unpack("<f", struct.pack("<i", int(value)))[0]
    return float(np.float32(value))


def _decode_param(ptype: int, raw: float) -> float:
    if ptype == _I:
        return float(struct.unpack("<i", struct.pack("<f", raw))[0])
    return float(np.float32(raw))


# --------------------------------------------------------------------------
# Records exposed to tests
# --------------------------------------------------------------------------


@dataclass(frozen=True)
class Setpoint:
    """One SET_POSITION_TARGET_LOCAL_NED as received (NED, NaN = not used)."""

    t: float  # time.monotonic() on receipt
    type_mask: int
    frame: int
    position: tuple[float, float, float]  # after type_mask, LOCAL_NED (BODY_NED rotated)
    velocity: tuple[float, float, float]
    acceleration: tuple[float, float, float]
    yaw: float
    yaw_rate: float
    accepted: bool  # published to the controller (PX4: offboard_control_mode published)
    raw: tuple[float, ...] = ()  # x, y, z, vx, vy, vz, afx, afy, afz as sent


@dataclass(frozen=True)
class CommandRecord:
    t: float
    command: int
    params: tuple[float, ...]
    result: int | None  # MAV_RESULT sent, None when not acknowledged (wrong target)
    source: tuple[int, int]


@dataclass
class _EvSample:
    t: float
    position: np.ndarray  # NED
    velocity: np.ndarray | None  # NED
    source: str


# --------------------------------------------------------------------------
# Plants in NED
# --------------------------------------------------------------------------


class _PlantNED:
    """Wraps a 3-D plant (axis 2 up) for NED use, with ground contact and free fall."""

    def __init__(self, kind: str, T: float, params: MultirotorParams) -> None:
        if kind not in ("realistic", "ideal"):
            raise ValueError(f"plant must be 'realistic' or 'ideal', got {kind!r}")
        self.kind = kind
        self.T = T
        self.params = params
        self._mr = Multirotor(params, T=T, n_agents=1, dim=3) if kind == "realistic" else None
        self._p = np.zeros(3)  # NED
        self._v = np.zeros(3)
        self._a = np.zeros(3)

    @staticmethod
    def _up(x: np.ndarray) -> np.ndarray:
        return np.array([[x[0], x[1], 0.0 - x[2]]])

    @staticmethod
    def _ned(x: np.ndarray) -> np.ndarray:
        return np.array([x[0, 0], x[0, 1], 0.0 - x[0, 2]])

    @property
    def p(self) -> np.ndarray:
        return self._p.copy()

    @property
    def v(self) -> np.ndarray:
        return self._v.copy()

    @property
    def a(self) -> np.ndarray:
        return self._a.copy()

    def reset(self, p: np.ndarray, v: np.ndarray) -> None:
        self._p = np.array(p, dtype=float)
        self._v = np.array(v, dtype=float)
        self._a = np.zeros(3)
        if self._mr is not None:
            self._mr.reset(self._up(self._p), self._up(self._v))

    def set_params(self, params: MultirotorParams) -> None:
        self.params = params
        if self._mr is not None:
            self._mr = Multirotor(params, T=self.T, n_agents=1, dim=3)
            self._mr.reset(self._up(self._p), self._up(self._v))

    def step(self, v_sp: np.ndarray, a_ff: np.ndarray | None) -> None:
        """One period T of PX4 velocity control (velocity setpoint, acceleration feed-forward), NED."""
        if self._mr is not None:
            self._mr.step(self._up(v_sp), None if a_ff is None else self._up(a_ff))
            self._p = self._ned(self._mr.p)
            self._v = self._ned(self._mr.v)
            self._a = self._ned(self._mr.a)
        else:
            pr = self.params
            v = np.array(v_sp, dtype=float)
            n = math.hypot(v[0], v[1])
            if n > pr.vel_max:
                v[:2] *= pr.vel_max / n
            v[2] = min(max(v[2], -pr.z_vel_max_up), pr.z_vel_max_dn)
            self._a = (v - self._v) / self.T
            self._p = self._p + v * self.T
            self._v = v
        self._ground()

    def fall(self) -> None:
        """Motors off: ballistic for one period (no drag)."""
        a = np.array([0.0, 0.0, GRAVITY])
        self._p = self._p + self._v * self.T + 0.5 * a * self.T**2
        self._v = self._v + a * self.T
        self._a = a
        if not self._ground():
            if self._mr is not None:
                self._mr.reset(self._up(self._p), self._up(self._v))

    def hold_on_ground(self) -> None:
        if self._p[2] != 0.0 or np.any(self._v != 0.0):
            self.reset(np.array([self._p[0], self._p[1], 0.0]), np.zeros(3))
        self._a = np.zeros(3)

    def _ground(self) -> bool:
        """Clamp at the ground plane (z = 0 NED is the home/origin altitude). True on contact."""
        if self._p[2] > 0.0:
            self.reset(np.array([self._p[0], self._p[1], 0.0]), np.zeros(3))
            return True
        return False


# --------------------------------------------------------------------------
# Raw MAVLink 2 packing for messages missing from pymavlink's common dialect
# --------------------------------------------------------------------------


def _crc_extra(name: str, fields: list[tuple[str, str, int]]) -> int:
    c = x25crc()
    c.accumulate_str(name + " ")
    for ftype, fname, alen in fields:
        c.accumulate_str(ftype + " ")
        c.accumulate_str(fname + " ")
        if alen:
            c.accumulate([alen])
    return (c.crc & 0xFF) ^ (c.crc >> 8)


_PROTOCOL_VERSION_ID = 300
_PROTOCOL_VERSION_CRC = _crc_extra(
    "PROTOCOL_VERSION",
    [("uint16_t", "version", 0), ("uint16_t", "min_version", 0), ("uint16_t", "max_version", 0),
     ("uint8_t", "spec_version_hash", 8), ("uint8_t", "library_version_hash", 8)],
)


# --------------------------------------------------------------------------
# The stand-in
# --------------------------------------------------------------------------

class _Writer:
    """File interface for pymavlink's MAVLink.send(): each packet is one datagram."""

    def __init__(self, owner: PX4StandIn) -> None:
        self._owner = owner

    def write(self, buf: bytes) -> None:
        self._owner._write(buf)


_STREAM_DEFAULT_HZ: dict[int, float] = {
    mavlink.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: 5.0,
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 5.0,
    mavlink.MAVLINK_MSG_ID_BATTERY_STATUS: 1.0,
    mavlink.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
    mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: 5.0,
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 30.0,
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 30.0,
    mavlink.MAVLINK_MSG_ID_ATTITUDE: 20.0,
    mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 30.0,
    mavlink.MAVLINK_MSG_ID_ODOMETRY: 30.0,
    mavlink.MAVLINK_MSG_ID_ALTITUDE: 10.0,
    mavlink.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0,
}

#: streams PX4 sends only when asked (SET_MESSAGE_INTERVAL), and their rate for an interval of 0
_ON_REQUEST_HZ: dict[int, float] = {mavlink.MAVLINK_MSG_ID_HIL_STATE_QUATERNION: 25.0}

_EARTH_RADIUS = 6371000.0  # CONSTANTS_RADIUS_OF_EARTH (lib/geo)
_DEFAULT_HOME = (47.397742, 8.545594, 488.0)  # PX4 SITL default (PX4_HOME_LAT/LON/ALT)


class PX4StandIn:
    """A PX4 v1.16 stand-in on UDP, for MAVSDK (see module docstring).

    Parameters
    ----------
    instance: SITL instance ``i``: system id ``1 + i``, GCS port ``14540 + i``.
    plant: ``"realistic"`` (:class:`sim_harness.plants.Multirotor`) or ``"ideal"``
        (velocity setpoint realised at once).
    gcs_host, gcs_port: where to send before any packet arrived (then: the sender).
    local_port: port to bind; None = ``18570 + i`` like SITL, 0 = ephemeral.
    home: (lat deg, lon deg, alt m AMSL) of home and of the local NED origin.
    start_ned: initial position (NED, m) relative to the origin, on the ground (z is forced to 0).
    armable: answer health "armable" and accept arming.
    rc: an RC receiver is present (SYS_STATUS RC bit; arming in manual modes allowed).
    params: overrides of :data:`PARAM_DEFAULTS`.
    rate_hz: physics / control rate (PX4 runs the position controller at the estimator rate).
    max_setpoints: length of the :attr:`setpoints` record.
    ground_z: the ENU height the local estimate reads on the ground without vision height (PX4 v1.16
        SIH with its GNSS-based EKF2 read -0.27 and -0.80 m); the estimate keeps that bias in flight.
    gcs_link: (host, port) of a ground station, as SITL's GCS link sends to UDP 14550: HEARTBEAT at 1 Hz
        goes there (from this stand-in's one socket); what it sends back is answered, but never moves the
        MAVSDK stream. Streams asked for with SET_MESSAGE_INTERVAL that PX4 does not stream by default
        (HIL_STATE_QUATERNION: the plant's ground truth) go to whoever asked, as PX4 sets streams per link.
    """

    def __init__(
        self,
        instance: int = 0,
        *,
        plant: str = "realistic",
        gcs_host: str = "127.0.0.1",
        gcs_port: int | None = None,
        local_port: int | None = None,
        home: tuple[float, float, float] = _DEFAULT_HOME,
        start_ned: tuple[float, float, float] = (0.0, 0.0, 0.0),
        armable: bool = True,
        rc: bool = False,
        params: dict[str, float] | None = None,
        rate_hz: float = 100.0,
        max_setpoints: int = 100_000,
        ground_z: float = 0.0,
        gcs_link: tuple[str, int] | None = None,
    ) -> None:
        if not 0 <= instance <= 253:
            raise ValueError(f"instance must be in 0..253, got {instance}")
        self.instance = int(instance)
        self.system_id = 1 + self.instance
        self.component_id = mavlink.MAV_COMP_ID_AUTOPILOT1
        self.gcs_address: tuple[str, int] = (gcs_host, 14540 + self.instance if gcs_port is None else int(gcs_port))
        self._bind_port = 18570 + self.instance if local_port is None else int(local_port)
        self.rate_hz = float(rate_hz)
        self.T = 1.0 / self.rate_hz

        self._lock = threading.RLock()
        self._send_lock = threading.Lock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._sock: socket.socket | None = None
        self._t0 = time.monotonic()

        # parameters
        self._param_types = {k: v[0] for k, v in PARAM_DEFAULTS.items()}
        self._params = {k: float(v[1]) for k, v in PARAM_DEFAULTS.items()}
        self._params["MAV_SYS_ID"] = float(self.system_id)
        for k, v in (params or {}).items():
            if k not in self._params:
                raise KeyError(f"unknown parameter {k!r}")
            self._params[k] = float(v)
        self._param_names = sorted(self._params)

        # vehicle
        self._plant = _PlantNED(plant, self.T, self._plant_params())
        self._plant.reset(np.array([start_ned[0], start_ned[1], 0.0]), np.zeros(3))
        self.plant_kind = plant
        self._origin = (float(home[0]), float(home[1]), float(home[2]))
        self._home = self._origin
        self._home_ned = np.array([start_ned[0], start_ned[1], 0.0])
        self._yaw = 0.0
        self.ground_z = float(ground_z)
        self._yaw_rate = 0.0
        self._armable = bool(armable)
        self._rc = bool(rc)
        self._armed = False
        self._armed_at = 0.0
        self._taken_off_since_arming = False
        self._motors_off = False  # flight termination / kill in air
        self._user_mode = "AUTO_LOITER"  # Commander: Hold once position is valid and no mode was chosen
        self._nav_state = "AUTO_LOITER"
        self._nav_state_after_disarming = "AUTO_LOITER"
        self._failsafe: str | None = None
        self._landed = True
        self._landed_since = 0.0
        self._landing_candidate_since: float | None = None
        self._target = self._plant.p  # position target (NED) of AUTO / POSCTL modes
        self._takeoff_alt = 0.0
        self._rtl_phase = ""
        self._rtl_alt = 0.0
        self._battery = 1.0
        self._flight_uuid = 0
        self._arming_time_utc = 0
        self._takeoff_time_utc = 0

        # offboard
        self._last_ocm = -math.inf  # time of the last valid offboard setpoint (offboard_control_mode)
        self._trajectory: Setpoint | None = None
        self._last_valid_sp: Setpoint | None = None
        self._setpoints: deque[Setpoint] = deque(maxlen=max_setpoints)
        self.setpoint_count = 0

        # external vision
        self._ev: _EvSample | None = None
        self.odometry_count = 0
        self.vision_position_count = 0

        # link
        self._link_down_until = 0.0
        self._link_down = False
        self._refuse: dict[int, list[int]] = {}
        self._gcs_seen: tuple[int, int] | None = None
        self._last_gcs_heartbeat = -math.inf

        # bookkeeping
        self.received: Counter[str] = Counter()
        self.sent: Counter[str] = Counter()
        self.commands: deque[CommandRecord] = deque(maxlen=10_000)
        self.statustexts: deque[tuple[float, int, str]] = deque(maxlen=1000)
        self.mode_changes: deque[tuple[float, str]] = deque(maxlen=10_000)
        self._intervals: dict[int, float] = {k: 1.0 / v for k, v in _STREAM_DEFAULT_HZ.items()}
        self._next_due: dict[int, float] = {}
        self._param_queue: deque[tuple[int, tuple[str, int] | None]] = deque()
        self._dest: tuple[str, int] | None = None
        self._reply_addr: tuple[str, int] | None = None
        self._gcs_locked = False
        self.gcs_link = None if gcs_link is None else (str(gcs_link[0]), int(gcs_link[1]))
        self._requested: dict[tuple[int, tuple[str, int]], float] = {}  # (msg id, requester) -> interval
        self._requested_due: dict[tuple[int, tuple[str, int]], float] = {}
        self._gcs_link_due = 0.0

        self._mav = mavlink.MAVLink(_Writer(self), srcSystem=self.system_id, srcComponent=self.component_id)
        self._mav.robust_parsing = True
        self._rx_mav = mavlink.MAVLink(None, srcSystem=self.system_id, srcComponent=self.component_id)
        self._rx_mav.robust_parsing = True

    # ------------------------------------------------------------------
    # lifecycle
    # ------------------------------------------------------------------

    def start(self) -> PX4StandIn:
        """Bind, then run the receive and the 100 Hz vehicle threads. Returns self."""
        if self._threads:
            raise RuntimeError("already started")
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind(("0.0.0.0", self._bind_port))
        sock.settimeout(0.05)
        self._sock = sock
        self._t0 = time.monotonic()
        self._stop.clear()
        for name, fn in (("rx", self._rx_loop), ("vehicle", self._vehicle_loop)):
            t = threading.Thread(target=fn, name=f"px4-standin-{self.instance}-{name}", daemon=True)
            self._threads.append(t)
            t.start()
        _log.info("PX4 stand-in %d (sysid %d) on UDP %d -> %s:%d", self.instance, self.system_id,
                  self.local_port, *self.gcs_address)
        return self

    def stop(self, timeout: float = 2.0) -> None:
        """Stop the threads and close the socket (idempotent)."""
        self._stop.set()
        for t in self._threads:
            t.join(timeout)
        self._threads = []
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def __enter__(self) -> PX4StandIn:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    @property
    def local_port(self) -> int:
        """The bound UDP port (after start())."""
        if self._sock is None:
            return self._bind_port
        return self._sock.getsockname()[1]

    # ------------------------------------------------------------------
    # state for tests
    # ------------------------------------------------------------------

    @property
    def mode(self) -> str:
        """Current nav_state name (what HEARTBEAT reports), e.g. 'AUTO_LOITER', 'OFFBOARD', 'POSCTL'."""
        with self._lock:
            return self._nav_state

    @property
    def user_mode(self) -> str:
        """The user-intended mode (differs from :attr:`mode` while a failsafe holds)."""
        with self._lock:
            return self._user_mode

    @property
    def custom_mode(self) -> int:
        return custom_mode_of(self.mode)

    @property
    def failsafe(self) -> str | None:
        with self._lock:
            return self._failsafe

    @property
    def armed(self) -> bool:
        with self._lock:
            return self._armed

    @property
    def landed(self) -> bool:
        with self._lock:
            return self._landed

    @property
    def position_ned(self) -> np.ndarray:
        """True position (m, NED) relative to the local origin."""
        with self._lock:
            return self._plant.p

    @property
    def velocity_ned(self) -> np.ndarray:
        with self._lock:
            return self._plant.v

    @property
    def estimated_position_ned(self) -> np.ndarray:
        """What LOCAL_POSITION_NED reports: external vision where EKF2_EV_CTRL fuses it, else the truth."""
        with self._lock:
            return self._est()[0]

    @property
    def yaw(self) -> float:
        with self._lock:
            return self._yaw

    @property
    def setpoints(self) -> list[Setpoint]:
        """Every SET_POSITION_TARGET_LOCAL_NED received so far (a copy)."""
        with self._lock:
            return list(self._setpoints)

    def setpoints_since(self, t: float) -> list[Setpoint]:
        with self._lock:
            return [s for s in self._setpoints if s.t >= t]

    @property
    def last_ev(self) -> _EvSample | None:
        """Latest external-vision sample (ODOMETRY or VISION_POSITION_ESTIMATE), NED."""
        with self._lock:
            return self._ev

    @property
    def home(self) -> tuple[float, float, float]:
        with self._lock:
            return self._home

    @property
    def link_up(self) -> bool:
        with self._lock:
            return not self._link_is_down(time.monotonic())

    def get_param(self, name: str) -> float:
        with self._lock:
            return self._params[name]

    def wait_for(self, predicate: Callable[[PX4StandIn], bool], timeout: float, poll: float = 0.01) -> bool:
        """Poll ``predicate(self)`` until true or ``timeout`` s pass; returns the last value."""
        end = time.monotonic() + timeout
        while True:
            if predicate(self):
                return True
            if time.monotonic() >= end:
                return False
            time.sleep(poll)

    # ------------------------------------------------------------------
    # test hooks
    # ------------------------------------------------------------------

    def pilot_mode_switch(self, mode: str = "POSCTL") -> bool:
        """As if the RC pilot flipped the mode switch (Commander: user mode intention from RC). True if taken."""
        name = self._mode_name(mode)
        with self._lock:
            ok, why = self._change_user_mode(name, source="rc")
            if not ok:
                self._statustext(mavlink.MAV_SEVERITY_CRITICAL, f"Switching to {name} is currently not available ({why})")
            return ok

    def drop_link(self, seconds: float | None = None) -> None:
        """Stop sending and ignore everything received for ``seconds`` (None: until :meth:`restore_link`)."""
        with self._lock:
            self._link_down = True
            self._link_down_until = math.inf if seconds is None else time.monotonic() + float(seconds)

    def restore_link(self) -> None:
        with self._lock:
            self._link_down = False
            self._link_down_until = 0.0

    def refuse_next(self, command_id: int, result: int = mavlink.MAV_RESULT_TEMPORARILY_REJECTED) -> None:
        """NACK the next COMMAND_LONG/INT with this id with ``result`` (queued per id)."""
        with self._lock:
            self._refuse.setdefault(int(command_id), []).append(int(result))

    def set_home(self, lat: float, lon: float, alt: float) -> None:
        """Set the home position (as MAV_CMD_DO_SET_HOME: the local origin stays)."""
        with self._lock:
            self._home = (float(lat), float(lon), float(alt))
            self._home_ned = self._global_to_ned(lat, lon, alt)
            self._send_home_position()

    def set_armable(self, armable: bool) -> None:
        """Make the pre-arm checks pass / fail (SYS_STATUS MAV_SYS_STATUS_PREARM_CHECK health)."""
        with self._lock:
            self._armable = bool(armable)

    def set_param(self, name: str, value: float) -> None:
        with self._lock:
            self._set_param(name, float(value))

    def set_mode(self, mode: str) -> bool:
        """Change the mode as a GCS command would (same checks as DO_SET_MODE)."""
        with self._lock:
            return self._change_user_mode(self._mode_name(mode), source="gcs")[0]

    # ------------------------------------------------------------------
    # sending
    # ------------------------------------------------------------------

    def _write(self, buf: bytes) -> None:
        """One datagram to the GCS (or, for a reply, to the requester)."""
        sock = self._sock
        if sock is None:
            return
        dest = self._dest or self.gcs_address
        try:
            sock.sendto(buf, dest)
        except OSError as e:  # GCS not there yet / socket closed
            _log.debug("sendto %s failed: %s", dest, e)

    def _link_is_down(self, now: float) -> bool:
        if self._link_down and now >= self._link_down_until:
            self._link_down = False
        return self._link_down

    def _send(self, msg, dest: tuple[str, int] | None = None) -> None:
        """Send to the GCS, or to ``dest`` (the sender of the request being answered)."""
        if self._link_is_down(time.monotonic()):
            return
        with self._send_lock:
            self._dest = dest
            try:
                self._mav.send(msg)
            finally:
                self._dest = None
        self.sent[msg.get_type()] += 1

    def _reply(self, msg) -> None:
        """Answer the packet being handled on the link it came from."""
        self._send(msg, self._reply_addr)

    def _send_raw(self, msgid: int, crc_extra: int, payload: bytes, dest: tuple[str, int] | None = None) -> None:
        if self._link_is_down(time.monotonic()):
            return
        while len(payload) > 1 and payload[-1] == 0:  # MAVLink 2 payload truncation
            payload = payload[:-1]
        with self._send_lock:
            seq = self._mav.seq
            self._mav.seq = (seq + 1) % 256
            hdr = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, seq, self.system_id, self.component_id,
                              msgid & 0xFFFF, msgid >> 16)
            crc = x25crc(hdr[1:] + payload)
            crc.accumulate([crc_extra])
            self._dest = dest
            try:
                self._write(hdr + payload + struct.pack("<H", crc.crc))
            finally:
                self._dest = None

    def _statustext(self, severity: int, text: str) -> None:
        self.statustexts.append((time.monotonic(), severity, text))
        _log.info("[%d] %s", self.instance, text)
        self._send(self._mav.statustext_encode(severity, text.encode()[:50]))
        if self._reply_addr is not None and self._reply_addr != self.gcs_address:
            self._reply(self._mav.statustext_encode(severity, text.encode()[:50]))

    def _ack(self, command: int, result: int, sysid: int, compid: int, progress: int = 0) -> None:
        self._reply(self._mav.command_ack_encode(command, result, progress, 0, sysid, compid))

    # ------------------------------------------------------------------
    # receive thread
    # ------------------------------------------------------------------

    def _rx_loop(self) -> None:
        while not self._stop.is_set():
            sock = self._sock
            if sock is None:
                return
            try:
                data, addr = sock.recvfrom(65535)
            except TimeoutError:
                continue
            except OSError:
                if self._stop.is_set():
                    return
                continue
            with self._lock:
                if self._link_is_down(time.monotonic()):
                    continue
                if not self._gcs_locked and (addr[0], addr[1]) != self.gcs_link:
                    self.gcs_address = (addr[0], addr[1])  # answer where the GCS's packets come from
                self._reply_addr = (addr[0], addr[1])
                try:
                    msgs = self._rx_mav.parse_buffer(data) or []
                except Exception as e:  # noqa: BLE001 - a malformed datagram must not kill the thread
                    _log.debug("bad datagram from %s: %s", addr, e)
                    continue
                for msg in msgs:
                    try:
                        self._handle(msg)
                    except Exception:  # noqa: BLE001
                        _log.exception("handling %s", msg.get_type())
                self._reply_addr = None

    def _handle(self, msg) -> None:
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            self.received["BAD_DATA"] += 1
            return
        self.received[mtype] += 1
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if src == (self.system_id, self.component_id):
            return
        now = time.monotonic()
        if mtype == "HEARTBEAT":
            if msg.type == mavlink.MAV_TYPE_GCS or msg.autopilot == mavlink.MAV_AUTOPILOT_INVALID:
                self._gcs_seen = src
                self._last_gcs_heartbeat = now
                # streams go to the GCS whose heartbeats we hear (MAVSDK sends them at 1 Hz)
                if self._reply_addr is not None:
                    self.gcs_address = self._reply_addr
                    self._gcs_locked = True
        elif mtype == "COMMAND_LONG":
            params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
            self._command(msg.command, params, msg.target_system, msg.target_component, src, is_int=False)
        elif mtype == "COMMAND_INT":
            if msg.x == 0x7FF80000 and msg.y == 0x7FF80000:  # NaN sent as int (mavlink_receiver.cpp)
                self._ack(msg.command, mavlink.MAV_RESULT_DENIED, *src)
                return
            if msg.x == 2147483647 and msg.y == 2147483647:
                p5 = p6 = math.nan
            else:
                p5, p6 = msg.x / 1e7, msg.y / 1e7
            params = (msg.param1, msg.param2, msg.param3, msg.param4, p5, p6, msg.z)
            self._command(msg.command, params, msg.target_system, msg.target_component, src, is_int=True)
        elif mtype == "SET_POSITION_TARGET_LOCAL_NED":
            self._on_setpoint(msg, now)
        elif mtype == "ODOMETRY":
            self._on_odometry(msg, now)
        elif mtype == "VISION_POSITION_ESTIMATE":
            self.vision_position_count += 1
            self._ev = _EvSample(now, np.array([msg.x, msg.y, msg.z], dtype=float), None, "VISION_POSITION_ESTIMATE")
        elif mtype == "PARAM_REQUEST_READ":
            if self._for_me(msg.target_system, msg.target_component):
                self._on_param_read(msg)
        elif mtype == "PARAM_REQUEST_LIST":
            if self._for_me(msg.target_system, msg.target_component):
                self._param_queue.extend((i, self._reply_addr) for i in range(len(self._param_names)))
        elif mtype == "PARAM_SET":
            if self._for_me(msg.target_system, msg.target_component):
                self._on_param_set(msg)
        elif mtype == "PING":
            if msg.target_system == 0 and msg.target_component == 0:  # a request (mavlink_main.cpp)
                self._reply(self._mav.ping_encode(msg.time_usec, msg.seq, src[0], src[1]))
        elif mtype == "TIMESYNC":
            if msg.tc1 == 0:  # request (MavlinkTimesync)
                self._reply(self._mav.timesync_encode(time.monotonic_ns(), msg.ts1))
        elif mtype in ("MISSION_REQUEST_LIST", "MISSION_CLEAR_ALL", "MISSION_COUNT"):
            if self._for_me(msg.target_system, msg.target_component):
                self._on_mission(msg, src)
        elif mtype == "FILE_TRANSFER_PROTOCOL":
            if msg.target_system in (0, self.system_id):
                self._on_ftp(msg, src)

    def _for_me(self, target_system: int, target_component: int) -> bool:
        return target_system in (0, self.system_id) and target_component in (0, self.component_id)

    # ------------------------------------------------------------------
    # commands (mavlink_receiver.cpp handle_message_command_both + Commander::handle_command)
    # ------------------------------------------------------------------

    def _command(self, cmd: int, p: tuple[float, ...], tsys: int, tcomp: int, src: tuple[int, int], is_int: bool) -> None:
        now = time.monotonic()
        if cmd in (mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, mavlink.MAV_CMD_REQUEST_PROTOCOL_VERSION):
            target_ok = tsys in (0, self.system_id)
        else:
            target_ok = tsys == self.system_id and tcomp in (self.component_id, mavlink.MAV_COMP_ID_ALL)
        if not target_ok:
            self.commands.append(CommandRecord(now, cmd, p, None, src))
            return
        if not is_int and cmd != mavlink.MAV_CMD_REQUEST_MESSAGE:
            lim = float(np.nextafter(np.float32(2147483647.0), np.float32(0)))
            if p[4] >= lim and p[5] >= lim and math.isfinite(p[4]):
                self._finish(cmd, p, mavlink.MAV_RESULT_DENIED, src)
                return
        queued = self._refuse.get(cmd)
        if queued:
            result = queued.pop(0)
            if not queued:
                del self._refuse[cmd]
            self._finish(cmd, p, result, src)
            return
        handler = {
            mavlink.MAV_CMD_REQUEST_MESSAGE: self._cmd_request_message,
            mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: lambda p: self._request_message(mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION),
            mavlink.MAV_CMD_REQUEST_PROTOCOL_VERSION: lambda p: self._request_message(_PROTOCOL_VERSION_ID),
            mavlink.MAV_CMD_GET_HOME_POSITION: lambda p: self._request_message(mavlink.MAVLINK_MSG_ID_HOME_POSITION),
            mavlink.MAV_CMD_REQUEST_FLIGHT_INFORMATION: lambda p: self._request_message(mavlink.MAVLINK_MSG_ID_FLIGHT_INFORMATION),
            mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: self._cmd_set_message_interval,
            mavlink.MAV_CMD_GET_MESSAGE_INTERVAL: self._cmd_get_message_interval,
            mavlink.MAV_CMD_COMPONENT_ARM_DISARM: self._cmd_arm_disarm,
            mavlink.MAV_CMD_NAV_TAKEOFF: self._cmd_takeoff,
            mavlink.MAV_CMD_NAV_LAND: lambda p: self._mode_cmd("AUTO_LAND"),
            mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH: lambda p: self._mode_cmd("AUTO_RTL"),
            mavlink.MAV_CMD_DO_SET_MODE: self._cmd_set_mode,
            mavlink.MAV_CMD_DO_FLIGHTTERMINATION: self._cmd_termination,
            mavlink.MAV_CMD_DO_SET_HOME: self._cmd_set_home,
            mavlink.MAV_CMD_DO_REPOSITION: self._cmd_reposition,
            mavlink.MAV_CMD_RUN_PREARM_CHECKS: lambda p: mavlink.MAV_RESULT_ACCEPTED,
            mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN: lambda p: mavlink.MAV_RESULT_DENIED,
        }.get(cmd)
        result = mavlink.MAV_RESULT_UNSUPPORTED if handler is None else handler(p)
        self._finish(cmd, p, result, src)

    def _finish(self, cmd: int, p: tuple[float, ...], result: int, src: tuple[int, int]) -> None:
        self.commands.append(CommandRecord(time.monotonic(), cmd, p, result, src))
        self._ack(cmd, result, *src)

    def _cmd_request_message(self, p: tuple[float, ...]) -> int:
        if not math.isfinite(p[0]):
            return mavlink.MAV_RESULT_DENIED
        return self._request_message(int(round(p[0])))

    def _request_message(self, msg_id: int) -> int:
        """handle_request_message_command: send the message once, ACCEPTED; DENIED if there is no such stream."""
        dest = self._reply_addr
        if msg_id == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            self._send_autopilot_version(dest)
        elif msg_id == _PROTOCOL_VERSION_ID:
            self._send_protocol_version(dest)
        elif msg_id == mavlink.MAVLINK_MSG_ID_HOME_POSITION:
            self._send_home_position(dest)
        elif msg_id == mavlink.MAVLINK_MSG_ID_FLIGHT_INFORMATION:
            self._send_flight_information(dest)
        elif msg_id in _STREAM_DEFAULT_HZ:
            self._send_stream(msg_id, time.monotonic(), dest)
        else:
            # e.g. COMPONENT_METADATA / COMPONENT_INFORMATION: PX4 serves them through MAVLink FTP,
            # which this stand-in does not implement; answer as PX4 does for a message it cannot send.
            return mavlink.MAV_RESULT_DENIED
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_set_message_interval(self, p: tuple[float, ...]) -> int:
        msg_id = int(p[0] + 0.5)
        if msg_id in _ON_REQUEST_HZ and self._reply_addr is not None:
            key = (msg_id, self._reply_addr)
            if p[1] < -0.5:
                self._requested.pop(key, None)
            else:
                self._requested[key] = 1.0 / _ON_REQUEST_HZ[msg_id] if p[1] < 0.5 else max(p[1] * 1e-6, self.T)
            self._requested_due.pop(key, None)
            return mavlink.MAV_RESULT_ACCEPTED
        if msg_id not in _STREAM_DEFAULT_HZ:
            return mavlink.MAV_RESULT_FAILED  # Mavlink::configure_stream: no such stream
        interval_us = p[1]
        if interval_us < -0.5:
            self._intervals[msg_id] = math.inf
        elif interval_us < 0.5:
            self._intervals[msg_id] = 1.0 / _STREAM_DEFAULT_HZ[msg_id]
        else:
            self._intervals[msg_id] = max(interval_us * 1e-6, self.T)
        self._next_due.pop(msg_id, None)
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_get_message_interval(self, p: tuple[float, ...]) -> int:
        msg_id = int(p[0] + 0.5)
        iv = self._intervals.get(msg_id)
        us = 0 if iv is None else (-1 if math.isinf(iv) else int(iv * 1e6))
        self._reply(self._mav.message_interval_encode(msg_id, us))
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_arm_disarm(self, p: tuple[float, ...]) -> int:
        action = int(round(p[0])) if math.isfinite(p[0]) else -1
        forced = math.isfinite(p[1]) and int(round(p[1])) == 21196
        if action == 1:
            ok, why = self._arm()
            if not ok:
                self._statustext(mavlink.MAV_SEVERITY_CRITICAL, f"Arming denied: {why}")
                return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
            return mavlink.MAV_RESULT_ACCEPTED
        if action == 0:
            if self._armed and not self._landed and not forced:
                self._statustext(mavlink.MAV_SEVERITY_CRITICAL, "Disarming denied: not landed")
                return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
            self._disarm("command" + (" (forced)" if forced else ""))
            return mavlink.MAV_RESULT_ACCEPTED
        self._statustext(mavlink.MAV_SEVERITY_CRITICAL, f"Unsupported ARM_DISARM param: {p[0]:.3f}")
        return mavlink.MAV_RESULT_DENIED  # PX4 leaves cmd_result at its initial value

    def _cmd_takeoff(self, p: tuple[float, ...]) -> int:
        alt_rel = self._params["MIS_TAKEOFF_ALT"]
        if math.isfinite(p[6]):
            alt_rel = p[6] - self._home[2]  # param7: AMSL altitude
        ok, why = self._change_user_mode("AUTO_TAKEOFF", source="gcs", takeoff_alt=alt_rel)
        if not ok:
            self._statustext(mavlink.MAV_SEVERITY_CRITICAL, f"Switching to Takeoff is currently not available ({why})")
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        return mavlink.MAV_RESULT_ACCEPTED

    def _mode_cmd(self, name: str) -> int:
        ok, why = self._change_user_mode(name, source="gcs")
        if not ok:
            self._statustext(mavlink.MAV_SEVERITY_CRITICAL, f"Switching to {name} is currently not available ({why})")
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        if name == "AUTO_LAND":
            self._statustext(mavlink.MAV_SEVERITY_INFO, "Landing at current position")
        elif name == "AUTO_RTL":
            self._statustext(mavlink.MAV_SEVERITY_INFO, "Returning to launch")
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_set_mode(self, p: tuple[float, ...]) -> int:
        name, why = _nav_state_from_set_mode(p[0], p[1], p[2])
        if name is None:
            self._statustext(mavlink.MAV_SEVERITY_CRITICAL, why)
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        return self._mode_cmd(name)

    def _cmd_termination(self, p: tuple[float, ...]) -> int:
        if not (math.isfinite(p[0]) and p[0] > 0.5):
            return mavlink.MAV_RESULT_DENIED
        if not self._armed:
            return mavlink.MAV_RESULT_DENIED
        self._terminate()
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_set_home(self, p: tuple[float, ...]) -> int:
        if math.isfinite(p[0]) and p[0] > 0.5:
            lat, lon, alt = self._ned_to_global(self._plant.p)
        elif all(math.isfinite(x) for x in (p[4], p[5], p[6])):
            lat, lon, alt = p[4], p[5], p[6]
        else:
            return mavlink.MAV_RESULT_DENIED
        self._home = (float(lat), float(lon), float(alt))
        self._home_ned = self._global_to_ned(lat, lon, alt)
        self._send_home_position()
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_reposition(self, p: tuple[float, ...]) -> int:
        """DO_REPOSITION (MAVSDK goto_location): loiter at lat/lon/alt; switch to Hold if the flag asks."""
        if not self._armed or self._landed:
            return mavlink.MAV_RESULT_DENIED
        tgt = self._plant.p if self._target is None else self._target.copy()
        if math.isfinite(p[4]) and math.isfinite(p[5]):
            n = self._global_to_ned(p[4], p[5], self._origin[2])
            tgt[0], tgt[1] = n[0], n[1]
        if math.isfinite(p[6]):
            tgt[2] = self._origin[2] - p[6]
        if math.isfinite(p[1]) and int(p[1]) & mavlink.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE:
            ok, _ = self._change_user_mode("AUTO_LOITER", source="gcs")
            if not ok:
                return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        if self._nav_state == "AUTO_LOITER":
            self._target = tgt
            return mavlink.MAV_RESULT_ACCEPTED
        return mavlink.MAV_RESULT_TEMPORARILY_REJECTED

    # ------------------------------------------------------------------
    # modes, arming, failsafe (Commander, UserModeIntention, failsafe.cpp, framework.cpp)
    # ------------------------------------------------------------------

    @staticmethod
    def _mode_name(mode: str) -> str:
        m = mode.upper().replace("-", "_")
        m = _MODE_ALIASES.get(m, m)
        if m not in NAV_STATES:
            raise ValueError(f"unknown mode {mode!r}; one of {sorted(NAV_STATES)}")
        return m

    def _offboard_signal_ok(self, now: float) -> bool:
        """offboardCheck.cpp: offboard_control_mode newer than COM_OF_LOSS_T."""
        return now < self._last_ocm + self._params["COM_OF_LOSS_T"]

    def _can_run(self, name: str, now: float) -> tuple[bool, str]:
        """HealthAndArmingChecks::canRun(nav_state) for the conditions this stand-in models."""
        if name == "OFFBOARD" and not self._offboard_signal_ok(now):
            return False, "no offboard signal"
        if name == "AUTO_MISSION":
            return False, "no valid mission"
        if name in ("AUTO_FOLLOW_TARGET", "AUTO_PRECLAND", "ORBIT"):
            return False, "not supported by the stand-in"
        return True, ""

    def _change_user_mode(self, name: str, source: str, takeoff_alt: float | None = None) -> tuple[bool, str]:
        """UserModeIntention::change: always allowed while disarmed, otherwise if the mode can run."""
        now = time.monotonic()
        if self._nav_state == "TERMINATION":
            return False, "flight terminated"
        if self._armed:
            ok, why = self._can_run(name, now)
            if not ok:
                return False, why
        if name == "AUTO_TAKEOFF":
            alt = self._params["MIS_TAKEOFF_ALT"] if takeoff_alt is None else takeoff_alt
            self._takeoff_alt = max(float(alt), 0.0)
        self._user_mode = name
        if name not in _PREVENT_ARMING or name == "TERMINATION":
            self._nav_state_after_disarming = name
        self._failsafe = None  # user takeover / mode change clears the mode fallback
        self._update_nav_state(now, entering=True)
        return True, ""

    def _arm_check(self, now: float) -> tuple[bool, str]:
        if not self._armable:
            return False, "pre-arm checks failed"
        name = self._user_mode
        if name in _PREVENT_ARMING:
            return False, f"mode {name} prevents arming"
        if name in _MANUAL_MODES and not self._rc:
            return False, "no manual control input"
        ok, why = self._can_run(name, now)
        if not ok:
            return False, why
        if self._motors_off:
            return False, "flight terminated"
        return True, ""

    def _arm(self) -> tuple[bool, str]:
        if self._armed:
            return True, ""
        now = time.monotonic()
        ok, why = self._arm_check(now)
        if not ok:
            return False, why
        self._armed = True
        self._armed_at = now
        self._taken_off_since_arming = False
        self._arming_time_utc = int(time.time() * 1e6)
        self._landing_candidate_since = None
        if self._nav_state in ("AUTO_LOITER", "POSCTL", "ALTCTL"):
            self._target = self._plant.p
        self._statustext(mavlink.MAV_SEVERITY_INFO, "Armed by external command")
        return True, ""

    def _disarm(self, why: str) -> None:
        if not self._armed:
            return
        self._armed = False
        self._failsafe = None
        self._flight_uuid += 1
        self._user_mode = self._nav_state_after_disarming  # UserModeIntention::onDisarm
        self._update_nav_state(time.monotonic(), entering=True)
        self._statustext(mavlink.MAV_SEVERITY_INFO, f"Disarmed by {why}")

    def _terminate(self) -> None:
        self._user_mode = "TERMINATION"
        self._nav_state_after_disarming = "TERMINATION"
        self._motors_off = True
        self._update_nav_state(time.monotonic(), entering=True)
        self._statustext(mavlink.MAV_SEVERITY_EMERGENCY, "Flight termination active")

    def _offboard_loss_action(self) -> str:
        """Failsafe::fromOffboardLossActParam(COM_OBL_RC_ACT) -> nav_state ('DISARM' for 7)."""
        act = int(self._params["COM_OBL_RC_ACT"])
        return {0: "POSCTL", 1: "ALTCTL", 2: "STAB", 3: "AUTO_RTL", 4: "AUTO_LAND", 5: "AUTO_LOITER",
                6: "TERMINATION", 7: "DISARM"}.get(act, "POSCTL")

    def _update_nav_state(self, now: float, entering: bool = False) -> None:
        """Failsafe::checkModeFallback for offboard loss (only while armed), then set nav_state."""
        fs = None
        if self._armed and self._user_mode == "OFFBOARD" and not self._offboard_signal_ok(now):
            fs = self._offboard_loss_action()
            if fs == "DISARM":
                self._statustext(mavlink.MAV_SEVERITY_CRITICAL, "Failsafe activated: offboard signal lost, disarming")
                self._disarm("failsafe")
                return
            if fs == "TERMINATION":
                self._terminate()
                return
            if self._failsafe != fs:
                self._statustext(mavlink.MAV_SEVERITY_CRITICAL, "Failsafe activated due to no offboard")
        elif self._failsafe is not None and self._user_mode == "OFFBOARD":
            self._statustext(mavlink.MAV_SEVERITY_INFO, "Failsafe cleared: offboard signal regained")
        self._failsafe = fs
        new = fs if fs is not None else self._user_mode
        if new != self._nav_state or entering:
            self._on_nav_state(self._nav_state, new, now)

    def _on_nav_state(self, old: str, new: str, now: float) -> None:
        if new == "AUTO_TAKEOFF":
            est = self._est()[0]
            alt_now = -est[2]
            tgt = est.copy()
            tgt[2] = -max(self._takeoff_alt, alt_now if not self._landed else 0.0)
            self._target = tgt
        elif new == "AUTO_LOITER":
            if old == "AUTO_TAKEOFF" and self._target is not None:
                pass  # Loiter at the takeoff target
            else:
                self._target = self._stopping_point()
        elif new in ("POSCTL", "ALTCTL", "STAB", "MANUAL", "ACRO"):
            self._target = self._stopping_point()
        elif new == "AUTO_LAND":
            self._target = self._est()[0]
        elif new == "AUTO_RTL":
            self._rtl_phase = "climb"
            self._target = self._est()[0]
            self._rtl_alt = self._rtl_return_alt(self._target)
        elif new == "OFFBOARD":
            self._trajectory = self._last_valid_sp  # the last trajectory_setpoint stays until a new one
        if new != old:
            self.mode_changes.append((now, new))
            _log.debug("[%d] nav_state %s -> %s", self.instance, old, new)
        self._nav_state = new

    def _stopping_point(self) -> np.ndarray:
        """Where braking at ~MPC_ACC_HOR ends: p + v|v|/(2 a) with a = 3 m/s^2 (PX4: trajectory stopping point)."""
        p, v = self._est()
        return p + v * np.abs(v) / (2.0 * 3.0)

    # ------------------------------------------------------------------
    # offboard setpoints (mavlink_receiver.cpp handle_message_set_position_target_local_ned)
    # ------------------------------------------------------------------

    def _on_setpoint(self, msg, now: float) -> None:
        tm = int(msg.type_mask)
        raw = (msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz, msg.afx, msg.afy, msg.afz)
        ignore = lambda bit: bool(tm & bit)  # noqa: E731
        nan = math.nan
        frame = int(msg.coordinate_frame)
        accepted = False
        pos = vel = acc = (nan, nan, nan)
        yaw = nan if ignore(mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE) else float(msg.yaw)
        yaw_rate = nan if ignore(mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE) else float(msg.yaw_rate)
        target_ok = (msg.target_system in (0, self.system_id)) and (msg.target_component in (0, self.component_id))
        valid_frame = True
        if frame == mavlink.MAV_FRAME_LOCAL_NED:
            pos = tuple(nan if ignore(b) else float(v) for b, v in zip(
                (mavlink.POSITION_TARGET_TYPEMASK_X_IGNORE, mavlink.POSITION_TARGET_TYPEMASK_Y_IGNORE,
                 mavlink.POSITION_TARGET_TYPEMASK_Z_IGNORE), raw[0:3]))
            vel = tuple(nan if ignore(b) else float(v) for b, v in zip(
                (mavlink.POSITION_TARGET_TYPEMASK_VX_IGNORE, mavlink.POSITION_TARGET_TYPEMASK_VY_IGNORE,
                 mavlink.POSITION_TARGET_TYPEMASK_VZ_IGNORE), raw[3:6]))
            acc = tuple(nan if ignore(b) else float(v) for b, v in zip(
                (mavlink.POSITION_TARGET_TYPEMASK_AX_IGNORE, mavlink.POSITION_TARGET_TYPEMASK_AY_IGNORE,
                 mavlink.POSITION_TARGET_TYPEMASK_AZ_IGNORE), raw[6:9]))
        elif frame == mavlink.MAV_FRAME_BODY_NED:
            c, s = math.cos(self._yaw), math.sin(self._yaw)
            vel_mask = (mavlink.POSITION_TARGET_TYPEMASK_VX_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_VY_IGNORE
                        | mavlink.POSITION_TARGET_TYPEMASK_VZ_IGNORE)
            acc_mask = (mavlink.POSITION_TARGET_TYPEMASK_AX_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_AY_IGNORE
                        | mavlink.POSITION_TARGET_TYPEMASK_AZ_IGNORE)
            if not tm & vel_mask:
                bx, by, bz = raw[3:6]
                vel = (c * bx - s * by, s * bx + c * by, float(bz))
            if not tm & acc_mask:
                bx, by, bz = raw[6:9]
                acc = (c * bx - s * by, s * bx + c * by, float(bz))  # yaw-only rotation (level attitude)
        else:
            valid_frame = False
            self._statustext(mavlink.MAV_SEVERITY_CRITICAL, f"SET_POSITION_TARGET_LOCAL_NED coordinate frame {frame} unsupported")
        if target_ok and valid_frame:
            has = [not all(math.isnan(x) for x in v) for v in (pos, vel, acc)]
            if has[2] and tm & mavlink.POSITION_TARGET_TYPEMASK_FORCE_SET:
                self._statustext(mavlink.MAV_SEVERITY_CRITICAL, "SET_POSITION_TARGET_LOCAL_NED force not supported")
            elif any(has):
                accepted = True
            else:
                self._statustext(mavlink.MAV_SEVERITY_CRITICAL, "SET_POSITION_TARGET_LOCAL_NED invalid")
        sp = Setpoint(now, tm, frame, pos, vel, acc, yaw, yaw_rate, accepted, tuple(float(x) for x in raw))
        self._setpoints.append(sp)
        self.setpoint_count += 1
        if accepted:
            self._last_ocm = now
            self._last_valid_sp = sp
            if self._nav_state == "OFFBOARD" or self._user_mode == "OFFBOARD":
                self._trajectory = sp  # trajectory_setpoint is only published in OFFBOARD
            if self._failsafe is not None:
                self._update_nav_state(now)

    # ------------------------------------------------------------------
    # external vision (handle_message_odometry / handle_message_vision_position_estimate)
    # ------------------------------------------------------------------

    def _on_odometry(self, msg, now: float) -> None:
        self.odometry_count += 1
        p_in = np.array([msg.x, msg.y, msg.z], dtype=float)
        fid = int(msg.frame_id)
        if not np.all(np.isfinite(p_in)):
            return
        if fid in (mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_LOCAL_FRD):
            pos = p_in
        elif fid in (mavlink.MAV_FRAME_LOCAL_ENU, mavlink.MAV_FRAME_LOCAL_FLU):
            pos = np.array([p_in[1], p_in[0], -p_in[2]])
        else:
            return
        v_in = np.array([msg.vx, msg.vy, msg.vz], dtype=float)
        vel = None
        if np.all(np.isfinite(v_in)):
            cid = int(msg.child_frame_id)
            if cid in (mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_LOCAL_FRD):
                vel = v_in
            elif cid in (mavlink.MAV_FRAME_LOCAL_ENU, mavlink.MAV_FRAME_LOCAL_FLU):
                vel = np.array([v_in[1], v_in[0], -v_in[2]])
            elif cid == mavlink.MAV_FRAME_BODY_FRD:
                w, x, y, z = msg.q
                if all(math.isfinite(c) for c in (w, x, y, z)):
                    R = np.array([
                        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
                    ])
                    vel = R @ v_in
        self._ev = _EvSample(now, pos, vel, "ODOMETRY")

    def _est(self) -> tuple[np.ndarray, np.ndarray]:
        """The "estimator": truth, replaced by external vision on the axes EKF2_EV_CTRL fuses (if fresh)."""
        p, v = np.array(self._plant.p, dtype=float), self._plant.v
        p[2] -= self.ground_z  # NED down: the estimate's height bias
        ev = self._ev
        ctrl = int(self._params["EKF2_EV_CTRL"])
        if ev is not None and ctrl and time.monotonic() - ev.t < 0.5:
            if ctrl & 1:
                p[0:2] = ev.position[0:2]
            if ctrl & 2:
                p[2] = ev.position[2]
            if ctrl & 4 and ev.velocity is not None:
                v = ev.velocity.copy()
        return p, v

    # ------------------------------------------------------------------
    # parameters (mavlink_parameters.cpp)
    # ------------------------------------------------------------------

    def _plant_params(self) -> MultirotorParams:
        kw = {attr: self._params[name] for name, attr in _PLANT_PARAMS.items()}
        return MultirotorParams(substeps=2, mocap_noise_std=0.0, velocity_noise_std=0.0, mocap_latency=0.0, **kw)

    def _send_param(self, name: str, dest: tuple[str, int] | None = None) -> None:
        ptype = self._param_types[name]
        self._send(self._mav.param_value_encode(name.encode(), _encode_param(ptype, self._params[name]), ptype,
                                                len(self._param_names), self._param_names.index(name)), dest)

    def _hash(self) -> int:
        h = 0
        for n in self._param_names:
            h = zlib.crc32(struct.pack("<16sf", n.encode(), _encode_param(self._param_types[n], self._params[n])), h)
        return h

    def _on_param_read(self, msg) -> None:
        if msg.param_index >= 0:
            if msg.param_index < len(self._param_names):
                self._send_param(self._param_names[msg.param_index], self._reply_addr)
            else:
                self._statustext(mavlink.MAV_SEVERITY_INFO, f"[pm] unknown param ID: {msg.param_index}")
            return
        name = msg.param_id.rstrip("\x00") if isinstance(msg.param_id, str) else msg.param_id.decode().rstrip("\x00")
        if name == "_HASH_CHECK":
            raw = struct.unpack("<f", struct.pack("<I", self._hash()))[0]
            self._reply(self._mav.param_value_encode(b"_HASH_CHECK", raw, mavlink.MAV_PARAM_TYPE_UINT32,
                                                    len(self._param_names), -1))
        elif name in self._params:
            self._send_param(name, self._reply_addr)
        else:
            self._statustext(mavlink.MAV_SEVERITY_INFO, f"[pm] unknown param: {name}")

    def _on_param_set(self, msg) -> None:
        name = msg.param_id.rstrip("\x00") if isinstance(msg.param_id, str) else msg.param_id.decode().rstrip("\x00")
        if name not in self._params:
            self._statustext(mavlink.MAV_SEVERITY_INFO, f"[pm] unknown param: {name}")
            return
        ptype = self._param_types[name]
        # PX4 param_set() copies the 4 bytes into the parameter's own storage type
        self._set_param(name, _decode_param(ptype, msg.param_value))
        self._send_param(name, self._reply_addr)
        if self._reply_addr != self.gcs_address:
            self._send_param(name)  # PX4 broadcasts parameter changes

    def _set_param(self, name: str, value: float) -> None:
        if name not in self._params:
            raise KeyError(f"unknown parameter {name!r}")
        if self._param_types[name] == _I:
            value = float(int(value))
        else:
            value = float(np.float32(value))
        self._params[name] = value
        if name in _PLANT_PARAMS:
            try:
                self._plant.set_params(self._plant_params())
            except Exception as e:  # noqa: BLE001 - out-of-range values: keep the plant, as PX4 would clamp
                _log.warning("parameter %s=%s not applied to the plant: %s", name, value, e)

    # ------------------------------------------------------------------
    # mission and FTP (answers where the stand-in does not help, as PX4 would answer an empty vehicle)
    # ------------------------------------------------------------------

    def _on_mission(self, msg, src: tuple[int, int]) -> None:
        mtype = msg.get_type()
        mission_type = getattr(msg, "mission_type", 0)
        if mtype == "MISSION_REQUEST_LIST":
            self._reply(self._mav.mission_count_encode(src[0], src[1], 0, mission_type))
        elif mtype == "MISSION_CLEAR_ALL":
            self._reply(self._mav.mission_ack_encode(src[0], src[1], mavlink.MAV_MISSION_ACCEPTED, mission_type))
        elif mtype == "MISSION_COUNT":
            self._reply(self._mav.mission_ack_encode(src[0], src[1], mavlink.MAV_MISSION_UNSUPPORTED, mission_type))

    def _on_ftp(self, msg, src: tuple[int, int]) -> None:
        payload = list(msg.payload)
        seq = payload[0] | (payload[1] << 8)
        session, opcode = payload[2], payload[3]
        # NAK (128+1); error FileNotFound (10) for open/list, else UnknownCommand (9)... as ERR codes of MAVLink FTP
        err = 10 if opcode in (3, 4, 6, 7, 14) else 9
        rsp = [0] * 251
        rsp[0], rsp[1] = (seq + 1) & 0xFF, ((seq + 1) >> 8) & 0xFF
        rsp[2], rsp[3], rsp[4], rsp[5] = session, 129, 1, opcode
        rsp[12] = err
        self._reply(self._mav.file_transfer_protocol_encode(0, src[0], src[1], rsp))

    # ------------------------------------------------------------------
    # vehicle thread: control, physics, land detector, telemetry
    # ------------------------------------------------------------------

    def _vehicle_loop(self) -> None:
        next_tick = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            if now < next_tick:
                time.sleep(min(next_tick - now, 0.005))
                continue
            steps = 0
            while next_tick <= now and steps < 5:  # catch up at most 5 periods, then drop time
                with self._lock:
                    try:
                        self._tick(next_tick)
                    except Exception:  # noqa: BLE001
                        _log.exception("vehicle tick")
                next_tick += self.T
                steps += 1
            if next_tick <= now:
                next_tick = now + self.T
            with self._lock:
                try:
                    self._telemetry(time.monotonic())
                except Exception:  # noqa: BLE001
                    _log.exception("telemetry")

    def _tick(self, now: float) -> None:
        self._update_nav_state(now)
        if self._armed and not self._motors_off:
            v_sp, a_ff, fly = self._control(now)
            on_ground = self._landed and not fly
            if on_ground:
                self._plant.hold_on_ground()
            else:
                self._plant.step(v_sp, a_ff)
        elif not self._landed or self._plant.p[2] < 0.0:
            self._plant.fall()
        else:
            self._plant.hold_on_ground()
        self._update_yaw()
        self._land_detector(now)
        if self._armed:
            self._battery = max(0.0, self._battery - self.T / 1200.0)  # ~20 min endurance

    def _limit(self, v: np.ndarray, xy_max: float, up_max: float, dn_max: float) -> np.ndarray:
        n = math.hypot(v[0], v[1])
        if n > xy_max > 0:
            v[:2] *= xy_max / n
        v[2] = min(max(v[2], -up_max), dn_max)
        return v

    def _goto(self, target: np.ndarray, xy_max: float, up_max: float, dn_max: float) -> np.ndarray:
        """PositionControl::_positionControl: v = P (target - p), P = MPC_XY_P / MPC_Z_P, limited."""
        p = self._est()[0]
        err = target - p
        v = np.array([self._params["MPC_XY_P"] * err[0], self._params["MPC_XY_P"] * err[1],
                      self._params["MPC_Z_P"] * err[2]])
        return self._limit(v, xy_max, up_max, dn_max)

    def _control(self, now: float) -> tuple[np.ndarray, np.ndarray | None, bool]:
        """(velocity setpoint NED, acceleration feed-forward or None, wants to fly) for the nav_state."""
        pr = self._params
        st = self._nav_state
        up_auto, dn_auto = pr["MPC_Z_V_AUTO_UP"], pr["MPC_Z_V_AUTO_DN"]
        zero = np.zeros(3)
        if self._target is None:
            self._target = self._plant.p
        if st == "OFFBOARD":
            return self._offboard_control()
        if st == "AUTO_TAKEOFF":
            if self._landed and self._target[2] >= -0.05:
                return zero, None, False
            v = self._goto(self._target, pr["MPC_XY_CRUISE"], pr["MPC_TKO_SPEED"], dn_auto)
            alt = -self._est()[0][2]
            acc_rad = pr["NAV_MC_ALT_RAD"]
            tko = -self._target[2]
            if 0 < tko < acc_rad:
                acc_rad = tko / 2.0
            if alt > tko - acc_rad:  # mission_block.cpp: takeoff reached -> Navigator switches to Loiter
                self._change_user_mode("AUTO_LOITER", source="navigator")
            return v, None, True
        if st == "AUTO_LAND":
            v = self._goto(self._target, pr["MPC_XY_CRUISE"], up_auto, dn_auto)
            v[2] = pr["MPC_LAND_SPEED"]
            return v, None, not self._landed
        if st == "AUTO_RTL":
            return self._rtl_control()
        if st in ("AUTO_LOITER", "POSCTL"):
            v = self._goto(self._target, pr["MPC_XY_CRUISE"], up_auto, dn_auto)
            return v, None, not self._landed
        if st == "ALTCTL":  # centred sticks: hold altitude, level (horizontal velocity decays)
            v = self._goto(self._target, 0.0, up_auto, dn_auto)
            v[0] = v[1] = 0.0
            return v, None, not self._landed
        if st in ("STAB", "MANUAL", "ACRO"):  # centred sticks, hover throttle
            return zero, None, not self._landed
        return zero, None, False

    def _offboard_control(self) -> tuple[np.ndarray, np.ndarray | None, bool]:
        """PositionControl with a trajectory_setpoint: NaN position -> velocity control with feed-forward."""
        sp = self._trajectory
        if sp is None:
            return np.zeros(3), None, not self._landed
        p, v_now = self._est()
        pr = self._params
        gains = (pr["MPC_XY_P"], pr["MPC_XY_P"], pr["MPC_Z_P"])
        v_sp = np.zeros(3)
        for i in range(3):
            ps, vs = sp.position[i], sp.velocity[i]
            if math.isfinite(ps):
                v_sp[i] = (vs if math.isfinite(vs) else 0.0) + gains[i] * (ps - p[i])
            elif math.isfinite(vs):
                v_sp[i] = vs
            else:
                v_sp[i] = v_now[i]  # acceleration-only axis: no velocity error
        a = np.array([x if math.isfinite(x) else 0.0 for x in sp.acceleration])
        a_ff = a if np.any(np.isfinite(sp.acceleration)) else None
        self._limit(v_sp, pr["MPC_XY_VEL_MAX"], pr["MPC_Z_VEL_MAX_UP"], pr["MPC_Z_VEL_MAX_DN"])
        wants_up = v_sp[2] < -0.05 or (a_ff is not None and a_ff[2] < -0.1)
        return v_sp, a_ff, (not self._landed) or wants_up

    def _rtl_return_alt(self, p: np.ndarray) -> float:
        """rtl.cpp: RTL_RETURN_ALT above home, lower inside RTL_MIN_DIST (RTL_CONE_ANG cone), never below now."""
        pr = self._params
        home = self._home_ned
        dist = math.hypot(p[0] - home[0], p[1] - home[1])
        ret = pr["RTL_RETURN_ALT"]
        cone = int(pr["RTL_CONE_ANG"])
        if cone > 0 and dist <= pr["RTL_MIN_DIST"]:
            h_min = dist / math.tan(math.radians(min(max(cone, 1), 89)))
            ret = min(max(h_min, 2.0 * pr["NAV_ACC_RAD"]), ret)
        return max(ret - home[2], -p[2])  # as a height above the origin

    def _rtl_control(self) -> tuple[np.ndarray, np.ndarray | None, bool]:
        pr = self._params
        p = self._est()[0]
        ret_alt = self._rtl_alt
        home = self._home_ned
        if self._rtl_phase == "climb":
            tgt = np.array([self._target[0], self._target[1], -ret_alt])
            if -p[2] > ret_alt - pr["NAV_MC_ALT_RAD"]:
                self._rtl_phase = "return"
                self._target = np.array([home[0], home[1], -ret_alt])
            return self._goto(tgt, pr["MPC_XY_CRUISE"], pr["MPC_Z_V_AUTO_UP"], pr["MPC_Z_V_AUTO_DN"]), None, not self._landed
        if self._rtl_phase == "return":
            if math.hypot(p[0] - home[0], p[1] - home[1]) < pr["NAV_ACC_RAD"]:
                self._rtl_phase = "land"
            return self._goto(self._target, pr["MPC_XY_CRUISE"], pr["MPC_Z_V_AUTO_UP"], pr["MPC_Z_V_AUTO_DN"]), None, True
        v = self._goto(np.array([home[0], home[1], p[2]]), pr["MPC_XY_CRUISE"], 0.0, 0.0)
        v[2] = pr["MPC_Z_V_AUTO_DN"] if home[2] - p[2] > pr["RTL_DESCEND_ALT"] else pr["MPC_LAND_SPEED"]
        return v, None, not self._landed

    def _update_yaw(self) -> None:
        max_rate = math.radians(self._params["MPC_YAWRAUTO_MAX"])
        rate = 0.0
        sp = self._trajectory if self._nav_state == "OFFBOARD" and self._armed else None
        if sp is not None and not self._landed:
            if math.isfinite(sp.yaw):
                err = (sp.yaw - self._yaw + math.pi) % (2 * math.pi) - math.pi
                rate = max(-max_rate, min(max_rate, 2.8 * err))  # MC_YAW_P
            elif math.isfinite(sp.yaw_rate):
                rate = sp.yaw_rate
        self._yaw_rate = rate
        self._yaw = (self._yaw + rate * self.T + math.pi) % (2 * math.pi) - math.pi

    def _land_detector(self, now: float) -> None:
        """MulticopterLandDetector, coarsely: airborne above 5 cm; landed after LNDMC_TRIG_TIME on the ground."""
        p, v = self._plant.p, self._plant.v
        was = self._landed
        if self._landed:
            if -p[2] > 0.05 or (self._armed and v[2] < -0.2):
                self._landed = False
                self._landing_candidate_since = None
                if self._armed:
                    self._taken_off_since_arming = True
                    self._takeoff_time_utc = int(time.time() * 1e6)
        else:
            near_ground = -p[2] < 0.05 and abs(v[2]) < 0.3 and math.hypot(v[0], v[1]) < 0.5
            if near_ground:
                if self._landing_candidate_since is None:
                    self._landing_candidate_since = now
                trig = self._params["LNDMC_TRIG_TIME"] if self._armed and not self._motors_off else 0.0
                if now - self._landing_candidate_since >= trig:
                    self._landed = True
            else:
                self._landing_candidate_since = None
        if self._landed and not was:
            self._landed_since = now
            if self._motors_off:
                self._armed = False
                self._motors_off = False
        # Commander auto disarm (COM_DISARM_LAND after a flight, COM_DISARM_PRFLT before takeoff)
        if self._armed and self._landed:
            if self._taken_off_since_arming:
                t = self._params["COM_DISARM_LAND"]
                if t > 0 and now - self._landed_since >= t:
                    self._disarm("auto disarm on land")
            else:
                t = self._params["COM_DISARM_PRFLT"]
                if t > 0 and now - max(self._armed_at, self._landed_since) >= t:
                    self._disarm("auto preflight disarming")

    # -- telemetry ---------------------------------------------------------

    def _telemetry(self, now: float) -> None:
        if self._link_is_down(now):
            return
        for msg_id, interval in self._intervals.items():
            if math.isinf(interval):
                continue
            due = self._next_due.get(msg_id, now)
            if now >= due:
                self._send_stream(msg_id, now)
                nxt = due + interval
                self._next_due[msg_id] = nxt if nxt > now else now + interval
        for key, interval in list(self._requested.items()):
            due = self._requested_due.get(key, now)
            if now >= due:
                self._send_stream(key[0], now, key[1])
                self._requested_due[key] = due + interval if due + interval > now else now + interval
        if self.gcs_link is not None and now >= self._gcs_link_due:
            self._gcs_link_due = now + 1.0
            self._send_stream(mavlink.MAVLINK_MSG_ID_HEARTBEAT, now, self.gcs_link)
        # PARAM_REQUEST_LIST answers, paced like PX4 (a few per loop)
        for _ in range(min(5, len(self._param_queue))):
            i, dest = self._param_queue.popleft()
            self._send_param(self._param_names[i], dest)

    def _time_boot_ms(self) -> int:
        return int((time.monotonic() - self._t0) * 1000) & 0xFFFFFFFF

    def _landed_state(self) -> int:
        if self._landed:
            return mavlink.MAV_LANDED_STATE_ON_GROUND
        if self._nav_state == "AUTO_TAKEOFF":
            return mavlink.MAV_LANDED_STATE_TAKEOFF
        if self._nav_state == "AUTO_LAND" or (self._nav_state == "AUTO_RTL" and self._rtl_phase == "land"):
            return mavlink.MAV_LANDED_STATE_LANDING
        return mavlink.MAV_LANDED_STATE_IN_AIR

    def _attitude(self) -> tuple[float, float, float]:
        a = self._plant.a if not self._landed else np.zeros(3)
        c, s = math.cos(self._yaw), math.sin(self._yaw)
        ax = c * a[0] + s * a[1]
        ay = -s * a[0] + c * a[1]
        tz = GRAVITY - a[2]
        pitch = -math.atan2(ax, max(tz, 1e-3))
        roll = math.atan2(ay, math.hypot(ax, max(tz, 1e-3)))
        return roll, pitch, self._yaw

    @staticmethod
    def _quat(roll: float, pitch: float, yaw: float) -> list[float]:
        cr, sr = math.cos(roll / 2), math.sin(roll / 2)
        cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
        cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
        return [cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
                cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy]

    def _global_to_ned(self, lat: float, lon: float, alt: float) -> np.ndarray:
        lat0, lon0, alt0 = self._origin
        n = math.radians(lat - lat0) * _EARTH_RADIUS
        e = math.radians(lon - lon0) * _EARTH_RADIUS * math.cos(math.radians(lat0))
        return np.array([n, e, alt0 - alt])

    def _ned_to_global(self, p: np.ndarray) -> tuple[float, float, float]:
        lat0, lon0, alt0 = self._origin
        lat = lat0 + math.degrees(p[0] / _EARTH_RADIUS)
        lon = lon0 + math.degrees(p[1] / (_EARTH_RADIUS * math.cos(math.radians(lat0))))
        return lat, lon, alt0 - p[2]

    def _sensors(self) -> tuple[int, int, int]:
        S = mavlink
        present = (S.MAV_SYS_STATUS_SENSOR_3D_GYRO | S.MAV_SYS_STATUS_SENSOR_3D_ACCEL | S.MAV_SYS_STATUS_SENSOR_3D_MAG
                   | S.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE | S.MAV_SYS_STATUS_SENSOR_GPS
                   | S.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL | S.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
                   | S.MAV_SYS_STATUS_SENSOR_YAW_POSITION | S.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
                   | S.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL | S.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
                   | S.MAV_SYS_STATUS_AHRS | S.MAV_SYS_STATUS_SENSOR_BATTERY | S.MAV_SYS_STATUS_PREARM_CHECK)
        if self._rc:
            present |= S.MAV_SYS_STATUS_SENSOR_RC_RECEIVER
        ev = self._ev
        if ev is not None and int(self._params["EKF2_EV_CTRL"]) and time.monotonic() - ev.t < 0.5:
            present |= S.MAV_SYS_STATUS_SENSOR_VISION_POSITION
        enabled = present
        health = present
        if not self._armable:
            health &= ~S.MAV_SYS_STATUS_PREARM_CHECK
        return present, enabled, health

    def _send_stream(self, msg_id: int, now: float, dest: tuple[str, int] | None = None) -> None:
        M = self._mav
        send = (lambda m: self._send(m, dest))  # noqa: E731
        tb = self._time_boot_ms()
        if msg_id == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            status = mavlink.MAV_STATE_ACTIVE if self._armed else mavlink.MAV_STATE_STANDBY
            if self._nav_state == "TERMINATION":
                status = mavlink.MAV_STATE_FLIGHT_TERMINATION
            elif self._failsafe is not None:
                status = mavlink.MAV_STATE_CRITICAL
            send(M.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4,
                                          _base_mode_flags(self._nav_state, self._armed),
                                          custom_mode_of(self._nav_state), status))
        elif msg_id == mavlink.MAVLINK_MSG_ID_SYS_STATUS:
            pr, en, he = self._sensors()
            send(M.sys_status_encode(pr, en, he, 150, int(self._voltage() * 1000), int(self._current() * 100),
                                           int(round(self._battery * 100)), 0, 0, 0, 0, 0, 0))
        elif msg_id == mavlink.MAVLINK_MSG_ID_BATTERY_STATUS:
            volts = [int(self._voltage() * 1000)] + [65535] * 9
            send(M.battery_status_encode(0, mavlink.MAV_BATTERY_FUNCTION_ALL, mavlink.MAV_BATTERY_TYPE_LIPO,
                                               32767, volts, int(self._current() * 100),
                                               int((1.0 - self._battery) * 5000), -1, int(round(self._battery * 100)),
                                               0, mavlink.MAV_BATTERY_CHARGE_STATE_OK, [0, 0, 0, 0], 0, 0))
        elif msg_id == mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            send(M.extended_sys_state_encode(mavlink.MAV_VTOL_STATE_UNDEFINED, self._landed_state()))
        elif msg_id == mavlink.MAVLINK_MSG_ID_HOME_POSITION:
            self._send_home_position(dest)
        elif msg_id == mavlink.MAVLINK_MSG_ID_GPS_RAW_INT:
            lat, lon, alt = self._ned_to_global(self._plant.p)
            v = self._plant.v
            gs = math.hypot(v[0], v[1])
            cog = int((math.degrees(math.atan2(v[1], v[0])) % 360) * 100) if gs > 0.1 else 65535
            send(M.gps_raw_int_encode(int(time.time() * 1e6), mavlink.GPS_FIX_TYPE_3D_FIX, int(lat * 1e7),
                                            int(lon * 1e7), int(alt * 1000), 70, 100, int(gs * 100), cog, 12,
                                            int(alt * 1000), 500, 700, 200, 0, 0))
        elif msg_id == mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            p, v = self._est()
            lat, lon, alt = self._ned_to_global(p)
            hdg = int((math.degrees(self._yaw) % 360) * 100)
            send(M.global_position_int_encode(tb, int(lat * 1e7), int(lon * 1e7), int(alt * 1000),
                                                    int((alt - self._home[2]) * 1000), int(v[0] * 100),
                                                    int(v[1] * 100), int(v[2] * 100), hdg))
        elif msg_id == mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            p, v = self._est()
            send(M.local_position_ned_encode(tb, *p, *v))
        elif msg_id == mavlink.MAVLINK_MSG_ID_ATTITUDE:
            r, pi, y = self._attitude()
            send(M.attitude_encode(tb, r, pi, y, 0.0, 0.0, self._yaw_rate))
        elif msg_id == mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION:
            r, pi, y = self._attitude()
            send(M.attitude_quaternion_encode(tb, *self._quat(r, pi, y), 0.0, 0.0, self._yaw_rate, [0, 0, 0, 0]))
        elif msg_id == mavlink.MAVLINK_MSG_ID_ODOMETRY:
            p, v = self._est()
            r, pi, y = self._attitude()
            c, s = math.cos(y), math.sin(y)
            vb = [c * v[0] + s * v[1], -s * v[0] + c * v[1], v[2]]  # yaw-only rotation into FRD
            cov = [math.nan] + [0.0] * 20
            send(M.odometry_encode(int((time.monotonic() - self._t0) * 1e6), mavlink.MAV_FRAME_LOCAL_NED,
                                         mavlink.MAV_FRAME_BODY_FRD, *p, self._quat(r, pi, y), *vb, 0.0, 0.0,
                                         self._yaw_rate, cov, cov, 0, mavlink.MAV_ESTIMATOR_TYPE_VIO, 100))
        elif msg_id == mavlink.MAVLINK_MSG_ID_ALTITUDE:
            p = self._est()[0]
            amsl = self._origin[2] - p[2]
            send(M.altitude_encode(int((time.monotonic() - self._t0) * 1e6), amsl, amsl, -p[2],
                                         amsl - self._home[2], math.nan, -p[2]))
        elif msg_id == mavlink.MAVLINK_MSG_ID_SYSTEM_TIME:
            send(M.system_time_encode(int(time.time() * 1e6), tb))
        elif msg_id == mavlink.MAVLINK_MSG_ID_HIL_STATE_QUATERNION:  # streams/HIL_STATE_QUATERNION.hpp: ground truth
            p, v, a = self._plant.p, self._plant.v, self._plant.a
            lat, lon, alt = self._ned_to_global(p)
            r, pi, y = self._attitude()
            mg = [int(round(max(-32767.0, min(32767.0, c / GRAVITY * 1000.0)))) for c in a]
            send(M.hil_state_quaternion_encode(int((time.monotonic() - self._t0) * 1e6), self._quat(r, pi, y), 0.0,
                                               0.0, self._yaw_rate, int(round(lat * 1e7)), int(round(lon * 1e7)),
                                               int(round(alt * 1000)), *(int(round(c * 100)) for c in v), 0, 0, *mg))

    def _voltage(self) -> float:
        return 4 * (3.5 + 0.7 * self._battery)

    def _current(self) -> float:
        return 12.0 if self._armed and not self._landed else (1.0 if self._armed else 0.5)

    def _send_home_position(self, dest: tuple[str, int] | None = None) -> None:
        lat, lon, alt = self._home
        h = self._home_ned
        self._send(self._mav.home_position_encode(int(lat * 1e7), int(lon * 1e7), int(alt * 1000), float(h[0]),
                                                  float(h[1]), float(h[2]), [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0,
                                                  int(time.time() * 1e6)), dest)

    def _send_autopilot_version(self, dest: tuple[str, int] | None = None) -> None:
        """Mavlink::send_autopilot_capabilities (mavlink_main.cpp); flight_sw_version v1.16.0 official."""
        C = mavlink
        caps = (C.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | C.MAV_PROTOCOL_CAPABILITY_MISSION_INT
                | C.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT | C.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | C.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE | C.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
                | C.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | getattr(C, "MAV_PROTOCOL_CAPABILITY_SET_ACTUATOR_TARGET", 256)  # not in pymavlink's common.xml
                | C.MAV_PROTOCOL_CAPABILITY_FLIGHT_TERMINATION | C.MAV_PROTOCOL_CAPABILITY_MAVLINK2)
        # no MAV_PROTOCOL_CAPABILITY_FTP: the stand-in has no MAVLink FTP server
        version = (1 << 24) | (16 << 16) | (0 << 8) | 255  # FIRMWARE_VERSION_TYPE_OFFICIAL
        git = [0x5A, 0x17, 0x16, 0x00, 0x00, 0x00, 0x00, 0x00]
        uid = 0x5354414E44494E00 | self.instance  # "STANDIN" + instance
        uid2 = list(b"PX4STANDIN") + [self.instance] + [0] * 7
        self._send(self._mav.autopilot_version_encode(caps, version, version, 0, 0, git, git, [0] * 8, 0x26AC, 0x11,
                                                      uid, uid2), dest)

    def _send_protocol_version(self, dest: tuple[str, int] | None = None) -> None:
        payload = struct.pack("<HHH8s8s", 200, 100, 200, bytes(8), bytes(8))
        self._send_raw(_PROTOCOL_VERSION_ID, _PROTOCOL_VERSION_CRC, payload, dest)
        self.sent["PROTOCOL_VERSION"] += 1

    def _send_flight_information(self, dest: tuple[str, int] | None = None) -> None:
        self._send(self._mav.flight_information_encode(self._time_boot_ms(), self._arming_time_utc,
                                                       self._takeoff_time_utc, self._flight_uuid, 0), dest)


# --------------------------------------------------------------------------
# program
# --------------------------------------------------------------------------


def _parse_address(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    if not host or not port.isdigit():
        raise argparse.ArgumentTypeError("expected HOST:PORT")
    return host, int(port)


def _parse_home(text: str) -> tuple[float, float, float]:
    parts = [float(x) for x in text.split(",")]
    if len(parts) != 3:
        raise argparse.ArgumentTypeError("home must be LAT,LON,ALT")
    return parts[0], parts[1], parts[2]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sim_harness.px4_standin",
                                 description="A PX4 v1.16 stand-in for MAVSDK on UDP (one SITL instance).")
    ap.add_argument("--instance", type=int, default=0, help="SITL instance i: sysid 1+i, GCS port 14540+i")
    ap.add_argument("--plant", choices=("realistic", "ideal"), default="realistic")
    ap.add_argument("--local-port", type=int, default=None, help="UDP port to bind (default 18570+i, 0 = ephemeral)")
    ap.add_argument("--gcs-host", default="127.0.0.1")
    ap.add_argument("--gcs-port", type=int, default=None, help="default 14540+i")
    ap.add_argument("--home", type=_parse_home, default=_DEFAULT_HOME, help="LAT,LON,ALT of home / local origin")
    ap.add_argument("--start-ned", type=_parse_home, default=(0.0, 0.0, 0.0), help="N,E,D start position (m)")
    ap.add_argument("--ground-z", type=float, default=0.0, metavar="M",
                    help="ENU height the local estimate reads on the ground (SIH's GNSS EKF2: -0.3 to -0.8)")
    ap.add_argument("--gcs-link", type=_parse_address, default=None, metavar="HOST:PORT",
                    help="a ground station like SITL's GCS link (127.0.0.1:14550): heartbeats, requested streams")
    ap.add_argument("--param", action="append", default=[], metavar="NAME=VALUE", help="parameter override")
    ap.add_argument("--log-level", default="INFO")
    args = ap.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s")
    overrides: dict[str, float] = {}
    for kv in args.param:
        name, _, value = kv.partition("=")
        overrides[name.strip()] = float(value)
    stand_in = PX4StandIn(args.instance, plant=args.plant, local_port=args.local_port, gcs_host=args.gcs_host,
                          gcs_port=args.gcs_port, home=args.home, start_ned=args.start_ned, params=overrides,
                          ground_z=args.ground_z, gcs_link=args.gcs_link)
    done = threading.Event()

    def _on_signal(signum, frame):  # noqa: ARG001
        done.set()

    signal.signal(signal.SIGTERM, _on_signal)
    signal.signal(signal.SIGINT, _on_signal)
    stand_in.start()
    print(f"px4_standin instance {args.instance} sysid {stand_in.system_id} udp {stand_in.local_port} -> "
          f"{stand_in.gcs_address[0]}:{stand_in.gcs_address[1]}", flush=True)
    try:
        while not done.wait(0.5):
            pass
    finally:
        stand_in.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
