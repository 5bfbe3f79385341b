"""The stand-in's commander: commands, flight modes, arming, failsafes, offboard setpoints, vision."""

from __future__ import annotations

import logging
import math
import os
import time

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from companion.frames import enu_to_ned, quat_to_matrix  # noqa: E402

from .link import _ON_REQUEST_HZ, _PROTOCOL_VERSION_ID, _STREAM_DEFAULT_HZ  # noqa: E402
from .modes import (  # noqa: E402
    _MANUAL_MODES,
    _MODE_ALIASES,
    _PREVENT_ARMING,
    NAV_STATES,
    _nav_state_from_set_mode,
)
from .records import CommandRecord, Setpoint, _EvSample  # noqa: E402

_log = logging.getLogger("sim_harness.px4_standin")


class Commander:
    """Commands, modes, arming and failsafes, offboard setpoints and external vision (PX4's Commander,
    navigator and mavlink_receiver)."""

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
        self._arming_time_utc = int(time.time() * 1e6)
        self._ld.armed(now)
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
            # takeoff.cpp: MIS_TAKEOFF_ALT above home, which is the estimate's ground (set at arming), not the origin
            est = self._est()[0]
            if self._landed:
                self._takeoff_ground = float(est[2])
            tgt = est.copy()
            tgt[2] = min(self._takeoff_ground - self._takeoff_alt, est[2] if not self._landed else math.inf)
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
            pos = enu_to_ned(p_in)
        else:
            return
        v_in = np.array([msg.vx, msg.vy, msg.vz], dtype=float)
        vel = None
        if np.all(np.isfinite(v_in)):
            cid = int(msg.child_frame_id)
            if cid in (mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_LOCAL_FRD):
                vel = v_in
            elif cid in (mavlink.MAV_FRAME_LOCAL_ENU, mavlink.MAV_FRAME_LOCAL_FLU):
                vel = enu_to_ned(v_in)
            elif cid == mavlink.MAV_FRAME_BODY_FRD:
                q = np.array(msg.q, dtype=float)
                if np.all(np.isfinite(q)) and np.linalg.norm(q) > 0:
                    vel = quat_to_matrix(q) @ v_in
        self._ev = _EvSample(now, pos, vel, "ODOMETRY", self._sync_stamp(msg.time_usec, now))

    @staticmethod
    def _ev_usable(ev: _EvSample) -> bool:
        """EKF2 fuses a vision sample at its measurement time: fresh (arrived in the last 0.5 s) and
        stamped neither in the future (it never leaves the buffer) nor stale."""
        now = time.monotonic()
        return now - ev.t < 0.5 and -0.05 < now - ev.t_sample < 0.5

    def _est(self) -> tuple[np.ndarray, np.ndarray]:
        """The "estimator": truth, replaced by external vision on the axes EKF2_EV_CTRL fuses (if fresh)."""
        p, v = np.array(self._plant.p, dtype=float), self._plant.v
        p[2] -= self.ground_z  # NED down: the estimate's height bias
        ev = self._ev
        ctrl = int(self._params["EKF2_EV_CTRL"])
        if ev is not None and ctrl and self._ev_usable(ev):
            if ctrl & 1:
                p[0:2] = ev.position[0:2]
            if ctrl & 2:
                p[2] = ev.position[2]
            if ctrl & 4 and ev.velocity is not None:
                v = ev.velocity.copy()
        return p, v

