"""The stand-in's controllers and plant: the vehicle thread, control per flight mode, the land detector."""

from __future__ import annotations

import logging
import math
import time

import numpy as np

from companion.models.autopilot import (
    hold_control,
    land_control,
    limit_velocity,
    offboard_flies,
    position_control,
    takeoff_control,
)

_log = logging.getLogger("sim_harness.px4_standin")


class Controllers:
    """The vehicle thread: PX4's position/velocity control per mode, the plant, yaw and the land detector."""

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

    def _goto(self, target: np.ndarray, xy_max: float, up_max: float, dn_max: float) -> np.ndarray:
        """PX4's position loop on the estimate, towards ``target`` (companion.models.autopilot)."""
        return position_control(self._est()[0], target, self._params, xy_max, up_max, dn_max)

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
            if self._landed and self._target[2] >= self._takeoff_ground - 0.05:
                return zero, None, False
            v, reached = takeoff_control(self._est()[0], self._target, pr, self._takeoff_ground)
            if reached:  # mission_block.cpp: takeoff reached -> Navigator switches to Loiter
                self._change_user_mode("AUTO_LOITER", source="navigator")
            return v, None, True
        if st == "AUTO_LAND":
            return land_control(self._est()[0], self._target, pr), None, not self._landed
        if st == "AUTO_RTL":
            return self._rtl_control()
        if st in ("AUTO_LOITER", "POSCTL"):
            return hold_control(self._est()[0], self._target, pr), None, not self._landed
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
        limit_velocity(v_sp, pr["MPC_XY_VEL_MAX"], pr["MPC_Z_VEL_MAX_UP"], pr["MPC_Z_VEL_MAX_DN"])
        return v_sp, a_ff, offboard_flies(self._landed, v_sp, a_ff)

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
        """The shared land detector (companion.models.autopilot), then Commander's auto-disarm."""
        motors = self._armed and not self._motors_off
        event = self._ld.update(now, self._plant.p, self._plant.v, self._armed,
                                self._params["LNDMC_TRIG_TIME"] if motors else 0.0)
        if event == "takeoff" and self._armed:
            self._takeoff_time_utc = int(time.time() * 1e6)
        elif event == "landed" and self._motors_off:
            self._armed = False
            self._motors_off = False
        why = self._ld.disarm_due(now, self._params) if self._armed else None
        if why:
            self._disarm(why)

    @property
    def _landed(self) -> bool:
        return self._ld.landed
