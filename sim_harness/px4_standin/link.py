"""The stand-in's MAVLink link: raw packing for what pymavlink lacks, the receive thread, sending and
the telemetry streams (PX4's mavlink module)."""

from __future__ import annotations

import logging
import math
import os
import struct
import time
from typing import TYPE_CHECKING

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402
from pymavlink.generator.mavcrc import x25crc  # noqa: E402

from sim_harness.plants import GRAVITY  # noqa: E402

from .modes import _base_mode_flags, custom_mode_of  # noqa: E402
from .records import _EvSample  # noqa: E402

if TYPE_CHECKING:
    from .standin import PX4StandIn

_log = logging.getLogger("sim_harness.px4_standin")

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
    mavlink.MAVLINK_MSG_ID_TIMESYNC: 10.0,  # PX4's requests (mavlink_main.cpp: TIMESYNC at 10 Hz on every link)
}

#: streams PX4 sends only when asked (SET_MESSAGE_INTERVAL), and their rate for an interval of 0
_ON_REQUEST_HZ: dict[int, float] = {mavlink.MAVLINK_MSG_ID_HIL_STATE_QUATERNION: 25.0}

_EARTH_RADIUS = 6371000.0  # CONSTANTS_RADIUS_OF_EARTH (lib/geo)
_DEFAULT_HOME = (47.397742, 8.545594, 488.0)  # PX4 SITL default (PX4_HOME_LAT/LON/ALT)


TIMESYNC_MAX_RTT_US = 10_000  # Timesync.hpp MAX_RTT_SAMPLE
TIMESYNC_CONVERGENCE = 500  # Timesync.hpp CONVERGENCE_WINDOW: samples before sync_stamp converts


class Link:
    """MAVLink in and out: the socket, the receive thread, sending, mission/FTP answers, telemetry streams."""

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
            self._ev = _EvSample(now, np.array([msg.x, msg.y, msg.z], dtype=float), None, "VISION_POSITION_ESTIMATE",
                                 self._sync_stamp(msg.usec, now))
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
            if msg.tc1 == 0:  # request (MavlinkTimesync): answered with our time
                self._reply(self._mav.timesync_encode(self._hrt_us() * 1000, msg.ts1))
            elif msg.tc1 > 0:  # the answer to one of ours
                self._timesync_update(self._hrt_us(), msg.tc1, msg.ts1)
        elif mtype in ("MISSION_REQUEST_LIST", "MISSION_CLEAR_ALL", "MISSION_COUNT"):
            if self._for_me(msg.target_system, msg.target_component):
                self._on_mission(msg, src)
        elif mtype == "FILE_TRANSFER_PROTOCOL":
            if msg.target_system in (0, self.system_id):
                self._on_ftp(msg, src)

    def _for_me(self, target_system: int, target_component: int) -> bool:
        return target_system in (0, self.system_id) and target_component in (0, self.component_id)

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

    # ------------------------------------------------------------------
    # MAVLink timesync (lib/timesync/Timesync.cpp, mavlink_timesync.cpp)
    # ------------------------------------------------------------------

    def _hrt_us(self) -> int:
        """hrt_absolute_time(): microseconds since boot."""
        return int((time.monotonic() - self._t0) * 1e6)

    def _timesync_update(self, now_us: int, tc1_ns: int, ts1_ns: int) -> None:
        """An answer to our TIMESYNC request: a sample of the offset if its round trip is under 10 ms
        (MAX_RTT_SAMPLE); converged after ``timesync_convergence`` samples (CONVERGENCE_WINDOW, 500)."""
        if ts1_ns <= 0 or now_us - ts1_ns // 1000 >= TIMESYNC_MAX_RTT_US:
            return
        offset = (ts1_ns // 1000 + now_us - (tc1_ns // 1000) * 2) / 2  # local - remote, us
        self._timesync_offset_us = offset if self.timesync_samples == 0 else \
            0.9 * self._timesync_offset_us + 0.1 * offset
        self.timesync_samples += 1

    @property
    def timesync_converged(self) -> bool:
        return self.timesync_samples >= self.timesync_convergence

    def _sync_stamp(self, usec: int, now: float) -> float:
        """Timesync::sync_stamp on the time.monotonic() scale: the remote's ``usec`` in our time once
        converged, else the arrival time ``now``."""
        if self.timesync_converged:
            return self._t0 + (int(usec) + self._timesync_offset_us) * 1e-6
        return now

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
        if ev is not None and int(self._params["EKF2_EV_CTRL"]) and self._ev_usable(ev):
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
        elif msg_id == mavlink.MAVLINK_MSG_ID_TIMESYNC:  # a request: tc1 0, ts1 our time in ns
            send(M.timesync_encode(0, self._hrt_us() * 1000))
        elif msg_id == mavlink.MAVLINK_MSG_ID_HIL_STATE_QUATERNION:  # streams/HIL_STATE_QUATERNION.hpp: ground truth
            p, v, a = self._plant.p, self._plant.v, self._plant.a
            lat, lon, alt = self._ned_to_global(p)
            r, pi, y = self._attitude()
            mg = [int(round(max(-32767.0, min(32767.0, c / GRAVITY * 1000.0)))) for c in a]
            # time_usec 0, as stock PX4 v1.16 sends it (its stream never sets the field)
            send(M.hil_state_quaternion_encode(0, self._quat(r, pi, y), 0.0,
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


