"""The stand-in's controllers and plant: the vehicle thread, control per flight mode, the land detector."""

from __future__ import annotations

import logging
import math
import time

import numpy as np

from sim_harness.plants import GRAVITY, Multirotor, MultirotorParams

_log = logging.getLogger("sim_harness.px4_standin")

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

