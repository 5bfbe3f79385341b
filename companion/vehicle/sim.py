"""The ``sim`` vehicle driver: an in-process stand-in for PX4 + MAVSDK.

The plant (companion.models: the realistic multirotor, or an ideal
vehicle) runs in real time in its own asyncio task, every ``dt`` seconds. A
small autopilot mimics what the daemon relies on in PX4:

* disarmed on the ground until ``arm``; ``takeoff`` climbs to the height and
  holds (AutopilotMode.TAKEOFF, then HOLD), ``hold`` holds the current point,
  ``land`` descends at 0.7 m/s (MPC_LAND_SPEED) and disarms on touchdown,
  ``kill`` cuts the motors (the vehicle falls);
* OFFBOARD is refused unless setpoints arrived within the last 0.5 s; in
  OFFBOARD the plant follows the latest setpoint, which (like MAVSDK, which
  re-sends the last setpoint at 20 Hz) it keeps following however old it is:
  the daemon's own watchdog must catch a stalled loop;
* test hooks: ``pilot_takeover()`` (the mode switches to MANUAL and the
  pilot holds position), ``lose_link()`` / ``restore_link()``,
  ``refuse_offboard``; the first three are its ``faults`` (``pilot_takeover``,
  ``link_loss``, ``link_restore``);
* simulated motion capture: ``measure()``, ``measure_latency`` old.

``set_setpoint`` and ``safe_setpoint_threadsafe`` may be called from any
thread (the watchdog runs in its own thread).
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time

import numpy as np

from ..models.multirotor import GRAVITY, Multirotor, MultirotorParams

from .base import AutopilotMode, Vehicle, VehicleError, VehicleState

log = logging.getLogger("companion.vehicle.sim")

POS_P = 0.95  # MPC_XY_P: the autopilot's position hold gain
Z_P = 1.0  # MPC_Z_P
LAND_SPEED = 0.7  # MPC_LAND_SPEED
TAKEOFF_SPEED = 1.0  # MPC_TKO_SPEED (1.5 in PX4; slower here to keep tests short but gentle)
OFFBOARD_FRESH = 0.5  # s: setpoints must be this fresh for OFFBOARD to be accepted


class IdealPlant:
    """A vehicle that follows the feed-forward acceleration exactly (or, with
    velocity only, reaches the velocity setpoint in one control period)."""

    def __init__(self, dt: float, T: float):
        self.dt, self.T = dt, T
        self.p = np.zeros((1, 3))
        self.v = np.zeros((1, 3))

    def reset(self, p0, v0) -> None:
        self.p = np.array(p0, dtype=float).reshape(1, 3)
        self.v = np.array(v0, dtype=float).reshape(1, 3)

    def step(self, v_sp, a_ff=None) -> None:
        v_sp = np.asarray(v_sp, dtype=float).reshape(1, 3)
        a = (v_sp - self.v) / self.T if a_ff is None else np.asarray(a_ff, dtype=float).reshape(1, 3)
        self.p = self.p + self.dt * self.v + 0.5 * self.dt ** 2 * a
        self.v = self.v + self.dt * a


class SimVehicle(Vehicle):
    simulates_mocap = True

    def __init__(self, *, plant: str = "realistic", params: MultirotorParams | None = None, T: float = 0.05,
                 dt: float = 0.01, home=(0.0, 0.0, 0.0), seed: int = 0, refuse_offboard: bool = False,
                 clock=time.time):
        self.dt = dt
        self.T = T
        self.clock = clock
        self.plant_kind = plant
        if plant == "realistic":
            self.plant = Multirotor(params or MultirotorParams(), T=dt, n_agents=1, dim=3)
        elif plant == "ideal":
            self.plant = IdealPlant(dt, T)
        else:
            raise ValueError(f"unknown plant {plant!r}: expected 'ideal' or 'realistic'")
        self.home = np.array(home, dtype=float)
        self.plant.reset(self.home[None], np.zeros((1, 3)))
        self.rng = np.random.default_rng(seed)
        self.refuse_offboard = refuse_offboard
        self._lock = threading.Lock()
        self._mode = AutopilotMode.UNKNOWN
        self._armed = False
        self._connected = False
        self._link = True
        self._killed = False
        self._target = self.home.copy()
        self._sp_v = np.zeros(3)
        self._sp_a: np.ndarray | None = None
        self._sp_time = -np.inf
        self.setpoints_received = 0
        self._timer: asyncio.Handle | None = None  # the plant's next step
        self._vz_fall = 0.0
        self._landed_since: float | None = None

    # ------------------------------------------------------------ lifecycle
    async def connect(self, timeout: float) -> None:
        self._connected = True
        self._mode = AutopilotMode.HOLD
        if self._timer is None:
            loop = asyncio.get_running_loop()
            self._timer = loop.call_soon(self._run, loop)

    async def close(self) -> None:
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None

    def _check_link(self, what: str) -> None:
        if not self._link or not self._connected:
            raise VehicleError(f"{what}: no link to the vehicle")

    # ------------------------------------------------------------- commands
    async def arm(self) -> None:
        self._check_link("arm")
        if self._killed:
            raise VehicleError("arm refused: the vehicle was killed")
        self._armed = True

    async def takeoff(self, altitude: float) -> None:
        self._check_link("takeoff")
        if not self._armed:
            raise VehicleError("takeoff refused: not armed")
        with self._lock:
            p = self.plant.p[0].copy()
            self._target = np.array([p[0], p[1], self.home[2] + altitude])
            self._mode = AutopilotMode.TAKEOFF

    def set_setpoint(self, velocity, acceleration, yaw_deg: float) -> None:
        if not self._link:
            return  # lost on the way, as over a dead radio link
        v = np.asarray(velocity, dtype=float).reshape(3)
        a = None if acceleration is None else np.asarray(acceleration, dtype=float).reshape(3)
        with self._lock:
            self._sp_v, self._sp_a, self._sp_time = v.copy(), None if a is None else a.copy(), self.clock()
            self.setpoints_received += 1

    def safe_setpoint_threadsafe(self) -> None:
        """Zero velocity, no feed-forward: what the watchdog sends when the loop stalls (a zero feed-forward
        would keep the ideal plant at its velocity)."""
        self.set_setpoint(np.zeros(3), None, 0.0)

    async def start_offboard(self) -> None:
        self._check_link("offboard")
        if self.refuse_offboard:
            raise VehicleError("offboard refused by the autopilot (COMMAND_ACK denied)")
        if self.clock() - self._sp_time > OFFBOARD_FRESH:
            raise VehicleError("offboard refused: no recent setpoints (stream setpoints before switching)")
        if not self._armed:
            raise VehicleError("offboard refused: not armed")
        self._mode = AutopilotMode.OFFBOARD

    async def stop_offboard(self) -> None:
        """Stop streaming; switch no mode (as the MAVSDK driver: a pilot may be flying)."""
        with self._lock:
            self._sp_time = -np.inf

    async def hold(self) -> None:
        self._check_link("hold")
        with self._lock:
            self._target = self.plant.p[0].copy()
            self._mode = AutopilotMode.HOLD

    async def land(self) -> None:
        self._check_link("land")
        with self._lock:
            self._target = self.plant.p[0].copy()
            self._mode = AutopilotMode.LAND

    async def kill(self) -> None:
        self._armed = False
        self._killed = True
        self._mode = AutopilotMode.OTHER

    # ------------------------------------------------------------ test hooks
    def pilot_takeover(self) -> None:
        with self._lock:
            self._target = self.plant.p[0].copy()
            self._mode = AutopilotMode.MANUAL

    def lose_link(self) -> None:
        self._link = False

    def restore_link(self) -> None:
        self._link = True

    @property
    def faults(self):
        return {"pilot_takeover": self.pilot_takeover, "link_loss": self.lose_link,
                "link_restore": self.restore_link}

    # ------------------------------------------------------------ telemetry
    def state(self) -> VehicleState:
        with self._lock:
            p, v = self.plant.p[0].copy(), self.plant.v[0].copy()
        return VehicleState(
            time=self.clock(), connected=self._connected and self._link, armed=self._armed,
            in_air=bool(p[2] - self.home[2] > 0.05), mode=self._mode, position=p, velocity=v, battery=1.0,
            health_ok=True,
        )

    @property
    def measure_latency(self) -> float:
        """The realistic plant's ``mocap_latency``; the ideal plant is measured exactly (0)."""
        return float(self.plant.params.mocap_latency) if isinstance(self.plant, Multirotor) else 0.0

    def measure(self) -> tuple[float, np.ndarray, np.ndarray]:
        """What motion capture sees now: (time, position, velocity), with the
        plant's noise and latency."""
        with self._lock:
            if isinstance(self.plant, Multirotor):
                p, v = self.plant.measure(self.rng)
                p, v = p[0], v[0]
            else:
                p, v = self.plant.p[0].copy(), self.plant.v[0].copy()
        return self.clock(), p, v

    # ----------------------------------------------------------- the plant
    def _autopilot_velocity(self, p: np.ndarray) -> np.ndarray:
        err = self._target - p
        v = np.array([POS_P * err[0], POS_P * err[1], Z_P * err[2]])
        if self._mode == AutopilotMode.TAKEOFF:
            v[2] = np.clip(v[2], -TAKEOFF_SPEED, TAKEOFF_SPEED)
            if abs(err[2]) < 0.05:
                self._mode = AutopilotMode.HOLD
        elif self._mode == AutopilotMode.LAND:
            v[2] = -LAND_SPEED
        return v

    def _step(self) -> None:
        with self._lock:
            p = self.plant.p[0].copy()
            on_ground = p[2] <= self.home[2] + 1e-3
            if not self._armed:
                if on_ground:
                    self._vz_fall = 0.0
                    return
                self._vz_fall -= GRAVITY * self.dt  # motors off in the air: it falls
                p[2] = max(self.home[2], p[2] + self._vz_fall * self.dt)
                self.plant.reset(p[None], np.zeros((1, 3)))
                return
            if self._mode == AutopilotMode.OFFBOARD:
                self.plant.step(self._sp_v[None], None if self._sp_a is None else self._sp_a[None])
            elif self._mode in (AutopilotMode.TAKEOFF, AutopilotMode.HOLD, AutopilotMode.LAND,
                                AutopilotMode.MANUAL):
                if self._mode != AutopilotMode.TAKEOFF and on_ground and self._mode != AutopilotMode.LAND:
                    return  # armed on the ground, idle
                self.plant.step(self._autopilot_velocity(p)[None], None)
            p = self.plant.p[0]
            if p[2] < self.home[2]:  # the ground
                q = p.copy()
                q[2] = self.home[2]
                self.plant.reset(q[None], np.zeros((1, 3)))
            if self._mode == AutopilotMode.LAND and self.plant.p[0][2] <= self.home[2] + 0.02:
                now = self.clock()
                self._landed_since = self._landed_since or now
                if now - self._landed_since > 0.3:  # touchdown: disarm (COM_DISARM_LAND, shortened)
                    self._armed = False
                    self._mode = AutopilotMode.HOLD
                    self._landed_since = None

    def _run(self, loop: asyncio.AbstractEventLoop, t: float | None = None) -> None:
        """The plant's step due at ``t`` (the first: now), and a timer for the next one at t + dt (a timer, not
        a task that sleeps: one wake-up of the loop per step instead of two)."""
        t = loop.time() if t is None else t
        try:
            self._step()
        except Exception:  # pragma: no cover - a plant bug must not kill the stand-in silently
            log.exception("sim vehicle step failed")
        self._timer = loop.call_at(t + self.dt, self._run, loop, t + self.dt)
