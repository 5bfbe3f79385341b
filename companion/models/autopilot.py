"""The emulated PX4 autopilot that both emulators share: the ``sim`` vehicle driver
(:mod:`companion.vehicle.sim`) and the PX4 stand-in (``sim_harness.px4_standin``, which adds MAVLink,
the commander's modes and failsafes on top).

Pure: numpy only, no IO and no clock (the caller passes ``now``). PX4's frame: NED metres from the
local origin, which lies on the ground (z = 0; the ground stops anything below it).

* :data:`PX4_DEFAULTS`: the PX4 v1.16 defaults of every parameter this module reads;
* :class:`Body`: the vehicle's motion under PX4's velocity control (the realistic multirotor of
  :mod:`companion.models.multirotor`, or the ideal vehicle), with ground contact and free fall;
* :func:`limit_velocity`, :func:`position_control`: PositionControl's limits and position loop;
* :func:`takeoff_control`, :func:`land_control`, :func:`hold_control`: the velocity setpoints of
  PX4's auto modes (Takeoff, Land, Hold/Position), and when a take-off counts as reached;
  :func:`offboard_flies`: when an offboard setpoint lifts a vehicle off the ground;
* :class:`LandDetector` and :func:`auto_disarm`: MulticopterLandDetector, coarsely, and
  Commander's auto-disarm after landing (COM_DISARM_LAND) or before take-off (COM_DISARM_PRFLT).

docs/plants.md ("The emulated autopilot") lists which PX4 source each piece mirrors.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

from .multirotor import GRAVITY, Multirotor, MultirotorParams

#: PX4 v1.16 defaults (mc_pos_control, navigator, land_detector and commander yaml) of what this module reads.
PX4_DEFAULTS: dict[str, float] = {
    "MPC_XY_P": 0.95,
    "MPC_Z_P": 1.0,
    "MPC_XY_CRUISE": 5.0,
    "MPC_XY_VEL_MAX": 12.0,
    "MPC_Z_VEL_MAX_UP": 3.0,
    "MPC_Z_VEL_MAX_DN": 1.5,
    "MPC_Z_V_AUTO_UP": 3.0,
    "MPC_Z_V_AUTO_DN": 1.5,
    "MPC_TKO_SPEED": 1.5,
    "MPC_LAND_SPEED": 0.7,
    "NAV_MC_ALT_RAD": 0.8,
    "LNDMC_TRIG_TIME": 1.0,
    "COM_DISARM_LAND": 2.0,
    "COM_DISARM_PRFLT": 10.0,
}

#: Above this height (m) the land detector reads the vehicle as airborne.
AIRBORNE_HEIGHT = 0.05


# --------------------------------------------------------------------------
# The body: the plant in NED, with ground contact and free fall
# --------------------------------------------------------------------------


class Body:
    """One vehicle's motion in NED, stepped every ``T`` s under PX4's velocity control.

    ``kind``:

    * ``"realistic"``: :class:`~companion.models.multirotor.Multirotor` (PX4's velocity PID, tilt and
      thrust limits, attitude lag);
    * ``"ideal"``: PX4's velocity loop with an ideal attitude: the acceleration is a_ff + P (v_sp - v) at
      once, with P = MPC_XY_VEL_P_ACC / MPC_Z_VEL_P_ACC (``params.vel_p_acc``, ``z_vel_p_acc``) and the
      velocity setpoint limited; no integrator, no tilt or thrust limit, no lag. It follows the
      feed-forward u_i as the paper's double integrator, eq. (1), does, and the P term holds it to the
      velocity setpoint, so that a stale or velocity-only setpoint is held, not drifted off.

    The ground (z = 0) stops the body; :meth:`fall` is motors off.
    """

    def __init__(self, kind: str, T: float, params: MultirotorParams | None = None):
        if kind not in ("realistic", "ideal"):
            raise ValueError(f"plant must be 'realistic' or 'ideal', got {kind!r}")
        if not (T > 0 and math.isfinite(T)):
            raise ValueError(f"T must be a positive finite period, got {T!r}")
        self.kind = kind
        self.T = float(T)
        self._mr = None
        self._p, self._v = np.zeros(3), np.zeros(3)
        self.set_params(params or MultirotorParams())
        self.reset(self._p, self._v)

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

    @property
    def on_ground(self) -> bool:
        return self._p[2] >= -1e-3

    @property
    def mocap_latency(self) -> float:
        """s: how old :meth:`measure` is (the realistic plant's ``mocap_latency``; the ideal body: 0)."""
        return float(self.params.mocap_latency) if self._mr is not None else 0.0

    def reset(self, p, v) -> None:
        self._p = np.array(p, dtype=float).reshape(3)
        self._v = np.array(v, dtype=float).reshape(3)
        self._a = np.zeros(3)
        if self._mr is not None:
            self._mr.reset(self._up(self._p), self._up(self._v))

    def set_params(self, params: MultirotorParams) -> None:
        self.params = params
        self._gain_p = np.array([params.vel_p_acc, params.vel_p_acc, params.z_vel_p_acc])
        if self.kind == "realistic":
            self._mr = Multirotor(params, T=self.T, n_agents=1, dim=3)
            self._mr.reset(self._up(self._p), self._up(self._v))

    def step(self, v_sp, a_ff=None) -> None:
        """One period T of PX4 velocity control: velocity setpoint and acceleration feed-forward (or None), NED."""
        if self._mr is not None:
            self._mr.step(self._up(v_sp), None if a_ff is None else self._up(a_ff))
            self._p = self._ned(self._mr.p)
            self._v = self._ned(self._mr.v)
            self._a = self._ned(self._mr.a)
        else:
            T, pr = self.T, self.params
            v = limit_velocity(np.array(v_sp, dtype=float).reshape(3), pr.vel_max, pr.z_vel_max_up, pr.z_vel_max_dn)
            a = self._gain_p * (v - self._v)
            if a_ff is not None:
                a += np.asarray(a_ff, dtype=float).reshape(3)
            self._p = self._p + T * self._v + 0.5 * T * T * a
            self._v = self._v + T * a
            self._a = a
        self._ground()

    def fall(self) -> None:
        """Motors off: ballistic for one period (no drag)."""
        a = np.array([0.0, 0.0, GRAVITY])
        T = self.T
        self._p = self._p + self._v * T + 0.5 * a * T * T
        self._v = self._v + a * T
        self._a = a
        if not self._ground() and self._mr is not None:
            self._mr.reset(self._up(self._p), self._up(self._v))

    def hold_on_ground(self) -> None:
        """Armed and idle, or disarmed, on the ground: at rest on it."""
        if self._p[2] != 0.0 or np.any(self._v != 0.0):
            self.reset(np.array([self._p[0], self._p[1], 0.0]), np.zeros(3))
        self._a = np.zeros(3)

    def measure(self, rng: np.random.Generator | None = None) -> tuple[np.ndarray, np.ndarray]:
        """What motion capture sees (NED position, velocity): the realistic plant's delayed, noisy reading
        (``mocap_latency`` old); the ideal body exactly."""
        if self._mr is None:
            return self.p, self.v
        p, v = self._mr.measure(rng)
        return self._ned(p), self._ned(v)

    def _ground(self) -> bool:
        """Clamp at the ground plane. True on contact."""
        if self._p[2] > 0.0:
            self.reset(np.array([self._p[0], self._p[1], 0.0]), np.zeros(3))
            return True
        return False


# --------------------------------------------------------------------------
# PX4's position control and auto modes (NED)
# --------------------------------------------------------------------------


def limit_velocity(v: np.ndarray, xy_max: float, up_max: float, dn_max: float) -> np.ndarray:
    """PositionControl's velocity limits, in place: horizontal norm <= ``xy_max`` (0: no bound), climb <=
    ``up_max``, descent <= ``dn_max`` (NED: z < 0 climbs)."""
    n = math.hypot(v[0], v[1])
    if n > xy_max > 0:
        v[:2] *= xy_max / n
    v[2] = min(max(v[2], -up_max), dn_max)
    return v


def position_control(p: np.ndarray, target: np.ndarray, prm: Mapping[str, float], xy_max: float, up_max: float,
                     dn_max: float) -> np.ndarray:
    """PositionControl::_positionControl: v = P (target - p), P = MPC_XY_P / MPC_Z_P, then limited."""
    err = target - p
    xy_p, z_p = prm["MPC_XY_P"], prm["MPC_Z_P"]
    return limit_velocity(np.array([xy_p * err[0], xy_p * err[1], z_p * err[2]]), xy_max, up_max, dn_max)


def hold_control(p: np.ndarray, target: np.ndarray, prm: Mapping[str, float]) -> np.ndarray:
    """Hold (AUTO_LOITER) and Position mode with centred sticks: fly to ``target`` and stay."""
    return position_control(p, target, prm, prm["MPC_XY_CRUISE"], prm["MPC_Z_V_AUTO_UP"], prm["MPC_Z_V_AUTO_DN"])


def takeoff_control(p: np.ndarray, target: np.ndarray, prm: Mapping[str, float],
                    ground: float = 0.0) -> tuple[np.ndarray, bool]:
    """Takeoff: climb to ``target`` at up to MPC_TKO_SPEED. Returns (velocity setpoint, reached): the take-off
    is reached (mission_block.cpp; the navigator then switches to Hold) once the height above home (NED z
    ``ground``) is within NAV_MC_ALT_RAD of the target's, or within half of a take-off height lower than that
    radius."""
    v = position_control(p, target, prm, prm["MPC_XY_CRUISE"], prm["MPC_TKO_SPEED"], prm["MPC_Z_V_AUTO_DN"])
    tko = ground - target[2]
    acc_rad = prm["NAV_MC_ALT_RAD"]
    if 0 < tko < acc_rad:
        acc_rad = tko / 2.0
    return v, bool(ground - p[2] > tko - acc_rad)


def offboard_flies(landed: bool, v_sp: np.ndarray, a_ff: np.ndarray | None) -> bool:
    """Whether an offboard setpoint flies the vehicle: in the air always; on the ground only once it asks to
    climb (velocity up faster than 5 cm/s, or an upward feed-forward over 0.1 m/s^2); else it rests there."""
    return not landed or v_sp[2] < -0.05 or (a_ff is not None and a_ff[2] < -0.1)


def land_control(p: np.ndarray, target: np.ndarray, prm: Mapping[str, float]) -> np.ndarray:
    """Land: hold the horizontal point ``target`` and descend at MPC_LAND_SPEED."""
    v = position_control(p, target, prm, prm["MPC_XY_CRUISE"], prm["MPC_Z_V_AUTO_UP"], prm["MPC_Z_V_AUTO_DN"])
    v[2] = prm["MPC_LAND_SPEED"]
    return v


# --------------------------------------------------------------------------
# Land detector and auto-disarm
# --------------------------------------------------------------------------


class LandDetector:
    """MulticopterLandDetector, coarsely: airborne above :data:`AIRBORNE_HEIGHT` (or sinking below the
    ground while armed); landed once near the ground and still for LNDMC_TRIG_TIME (at once with the motors
    off). ``landed_since``: when it last landed. It also keeps what Commander's auto-disarm needs: when the
    vehicle was armed (:meth:`armed`) and whether it has taken off since (``taken_off``)."""

    def __init__(self, now: float = 0.0):
        self.landed = True
        self.landed_since = now
        self.candidate_since: float | None = None
        self.armed_at = 0.0
        self.taken_off = False

    def armed(self, now: float) -> None:
        """The vehicle was armed at ``now``: no take-off since, and a landing candidate starts afresh."""
        self.armed_at, self.taken_off, self.candidate_since = now, False, None

    def update(self, now: float, p: np.ndarray, v: np.ndarray, armed: bool, trig_time: float) -> str | None:
        """One detector step: ``"takeoff"`` or ``"landed"`` when the state changes, else None. ``trig_time``:
        LNDMC_TRIG_TIME with the motors running, 0 with them off."""
        if self.landed:
            if -p[2] > AIRBORNE_HEIGHT or (armed and v[2] < -0.2):
                self.landed = False
                self.candidate_since = None
                self.taken_off = self.taken_off or armed
                return "takeoff"
            return None
        near_ground = -p[2] < AIRBORNE_HEIGHT and abs(v[2]) < 0.3 and math.hypot(v[0], v[1]) < 0.5
        if not near_ground:
            self.candidate_since = None
            return None
        if self.candidate_since is None:
            self.candidate_since = now
        if now - self.candidate_since >= trig_time:
            self.landed = True
            self.landed_since = now
            return "landed"
        return None

    def disarm_due(self, now: float, prm: Mapping[str, float]) -> str | None:
        """For an armed vehicle: the reason Commander auto-disarms it now (:func:`auto_disarm`), else None."""
        if not self.landed:
            return None
        return auto_disarm(now, self.landed_since, self.armed_at, self.taken_off, prm)


def auto_disarm(now: float, landed_since: float, armed_at: float, taken_off: bool,
                prm: Mapping[str, float]) -> str | None:
    """Commander's auto-disarm of an armed, landed vehicle: the reason when it is due, else None.
    COM_DISARM_LAND after a flight, COM_DISARM_PRFLT before the first take-off; 0 or less disables either."""
    if taken_off:
        t = prm["COM_DISARM_LAND"]
        return "auto disarm on land" if t > 0 and now - landed_since >= t else None
    t = prm["COM_DISARM_PRFLT"]
    return "auto preflight disarming" if t > 0 and now - max(armed_at, landed_since) >= t else None
