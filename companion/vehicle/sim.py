"""The ``sim`` vehicle driver: an in-process stand-in for PX4 + MAVSDK.

The emulated autopilot of :mod:`companion.models.autopilot` (the one the PX4 stand-in shares: its body,
position control, take-off, landing, land detector and auto-disarm, with PX4 v1.16's defaults) runs in
real time in its own asyncio timer, every ``dt`` seconds, in PX4's NED frame about ``home``. A small
commander mimics what the daemon relies on in PX4:

* disarmed on the ground until ``arm``, and disarmed again after COM_DISARM_PRFLT (10 s) on the ground
  without a take-off; ``takeoff`` climbs at MPC_TKO_SPEED to the height (AutopilotMode.TAKEOFF, then HOLD
  once within NAV_MC_ALT_RAD of it, and on up to it), ``hold`` holds the current point, ``land`` descends at
  MPC_LAND_SPEED and disarms COM_DISARM_LAND after the land detector's touchdown (LNDMC_TRIG_TIME), ``kill``
  cuts the motors (the vehicle falls); ``autopilot`` overrides those parameters;
* OFFBOARD is refused unless setpoints arrived within the last 0.5 s; in
  OFFBOARD the plant follows the latest setpoint, which (like MAVSDK, which
  re-sends the last setpoint at 20 Hz) it keeps following however old it is:
  the daemon's own watchdog must catch a stalled loop;
* test hooks: ``pilot_takeover()`` (the mode switches to MANUAL and the
  pilot holds position), ``lose_link()`` / ``restore_link()``,
  ``refuse_offboard``, ``hover_at(p)``; the first three are its ``faults`` (``pilot_takeover``,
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
from collections.abc import Mapping

import numpy as np

from ..frames import enu_to_ned
from ..models import autopilot as ap
from ..models.multirotor import MultirotorParams

from .base import AutopilotMode, Vehicle, VehicleError, VehicleState

log = logging.getLogger("companion.vehicle.sim")

OFFBOARD_FRESH = 0.5  # s: setpoints must be this fresh for OFFBOARD to be accepted


class SimVehicle(Vehicle):
    simulates_mocap = True

    def __init__(self, *, plant: str = "realistic", params: MultirotorParams | None = None, T: float = 0.05,
                 dt: float = 0.01, home=(0.0, 0.0, 0.0), seed: int = 0, refuse_offboard: bool = False,
                 clock=time.time, autopilot: Mapping[str, float] | None = None):
        """plant: the body (companion.models.autopilot.Body: ``realistic`` or ``ideal``), stepped every ``dt``
        s; T: the control period; autopilot: overrides of :data:`companion.models.autopilot.PX4_DEFAULTS`."""
        self.dt = dt
        self.T = T
        self.clock = clock
        self.plant_kind = plant
        self.prm = dict(ap.PX4_DEFAULTS)
        for k, v in (autopilot or {}).items():
            if k not in self.prm:
                raise ValueError(f"unknown autopilot parameter {k!r}: expected one of {', '.join(self.prm)}")
            self.prm[k] = float(v)
        self.body = ap.Body(plant, dt, params)
        self.home = np.array(home, dtype=float)
        self.rng = np.random.default_rng(seed)
        self.refuse_offboard = refuse_offboard
        self._lock = threading.Lock()
        self._mode = AutopilotMode.UNKNOWN
        self._armed = False
        self._connected = False
        self._link = True
        self._killed = False
        self._ld = ap.LandDetector(clock())
        self._target = np.zeros(3)  # NED, of TAKEOFF / HOLD / LAND / MANUAL
        self._sp_v = np.zeros(3)  # ENU, as sent
        self._sp_ned: tuple[np.ndarray, np.ndarray | None] = (np.zeros(3), None)
        self._sp_time = -np.inf
        self.setpoints_received = 0
        self._timer: asyncio.Handle | None = None  # the plant's next step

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
        with self._lock:
            if not self._armed:
                self._armed = True
                self._ld.armed(self.clock())

    async def takeoff(self, altitude: float) -> None:
        self._check_link("takeoff")
        if not self._armed:
            raise VehicleError("takeoff refused: not armed")
        with self._lock:
            p = self.body.p
            self._target = np.array([p[0], p[1], -float(altitude)])
            self._mode = AutopilotMode.TAKEOFF

    def set_setpoint(self, velocity, acceleration, yaw_deg: float) -> None:
        if not self._link:
            return  # lost on the way, as over a dead radio link
        v = np.asarray(velocity, dtype=float).reshape(3)
        a = None if acceleration is None else np.asarray(acceleration, dtype=float).reshape(3)
        ned = (enu_to_ned(v), None if a is None else enu_to_ned(a))
        with self._lock:
            self._sp_v, self._sp_time = v.copy(), self.clock()
            self._sp_ned = ned
            self.setpoints_received += 1

    def safe_setpoint_threadsafe(self) -> None:
        """Zero velocity, no feed-forward: what the watchdog sends when the loop stalls."""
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
        self._switch(AutopilotMode.HOLD)

    async def land(self) -> None:
        self._check_link("land")
        self._switch(AutopilotMode.LAND)

    async def kill(self) -> None:
        with self._lock:
            self._armed = False
            self._killed = True
            self._mode = AutopilotMode.OTHER

    def _switch(self, mode: AutopilotMode) -> None:
        """To an auto or pilot mode that holds (or lands at) the point where the vehicle is now."""
        with self._lock:
            self._target = self.body.p
            self._mode = mode

    # ------------------------------------------------------------ test hooks
    def pilot_takeover(self) -> None:
        self._switch(AutopilotMode.MANUAL)

    def lose_link(self) -> None:
        self._link = False

    def restore_link(self) -> None:
        self._link = True

    def hover_at(self, position) -> None:
        """Put the vehicle armed and flying in HOLD at ``position`` (ENU), as after a daemon restart in flight."""
        ned = enu_to_ned(np.asarray(position, dtype=float) - self.home)
        with self._lock:
            self.body.reset(ned, np.zeros(3))
            self._armed, self._target = True, ned.copy()
            self._ld.landed, self._ld.taken_off = ned[2] > -ap.AIRBORNE_HEIGHT, True
            self._mode = AutopilotMode.HOLD

    @property
    def faults(self):
        return {"pilot_takeover": self.pilot_takeover, "link_loss": self.lose_link,
                "link_restore": self.restore_link}

    # ------------------------------------------------------------ telemetry
    def _enu(self, p_ned: np.ndarray) -> np.ndarray:
        return self.home + enu_to_ned(p_ned)

    def state(self) -> VehicleState:
        with self._lock:
            p, v, landed = self.body.p, self.body.v, self._ld.landed
        return VehicleState(
            time=self.clock(), connected=self._connected and self._link, armed=self._armed,
            in_air=not landed, mode=self._mode, position=self._enu(p), velocity=enu_to_ned(v), battery=1.0,
            health_ok=True,
        )

    @property
    def measure_latency(self) -> float:
        """The realistic plant's ``mocap_latency``; the ideal plant is measured exactly (0)."""
        return self.body.mocap_latency

    def measure(self) -> tuple[float, np.ndarray, np.ndarray]:
        """What motion capture sees now: (time, position, velocity), with the
        plant's noise and latency."""
        with self._lock:
            p, v = self.body.measure(self.rng)
        return self.clock(), self._enu(p), enu_to_ned(v)

    # ----------------------------------------------------------- the autopilot
    def _control(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray | None, bool]:
        """(velocity setpoint NED, feed-forward or None, wants to fly) of the mode, from the shared autopilot."""
        mode, prm = self._mode, self.prm
        if mode == AutopilotMode.OFFBOARD:
            v_sp, a_ff = self._sp_ned
            return v_sp, a_ff, ap.offboard_flies(self._ld.landed, v_sp, a_ff)
        if mode == AutopilotMode.TAKEOFF:
            v, reached = ap.takeoff_control(p, self._target, prm)
            if reached:  # the navigator switches to Hold, which climbs on to the take-off point
                self._mode = AutopilotMode.HOLD
            return v, None, True
        if mode == AutopilotMode.LAND:
            return ap.land_control(p, self._target, prm), None, not self._ld.landed
        if mode in (AutopilotMode.HOLD, AutopilotMode.MANUAL):
            return ap.hold_control(p, self._target, prm), None, not self._ld.landed
        return np.zeros(3), None, False

    def _step(self) -> None:
        with self._lock:
            now = self.clock()
            body = self.body
            if not self._armed:
                if body.on_ground:
                    body.hold_on_ground()
                else:
                    body.fall()  # motors off in the air
            else:
                v_sp, a_ff, fly = self._control(body.p)
                if fly:
                    body.step(v_sp, a_ff)
                else:
                    body.hold_on_ground()  # armed on the ground, idle
            self._ld.update(now, body.p, body.v, self._armed, self.prm["LNDMC_TRIG_TIME"] if self._armed else 0.0)
            if self._armed and self._ld.disarm_due(now, self.prm):
                self._armed = False
                if self._mode == AutopilotMode.LAND:
                    self._mode = AutopilotMode.HOLD

    def _run(self, loop: asyncio.AbstractEventLoop, t: float | None = None) -> None:
        """The plant's step due at ``t`` (the first: now), and a timer for the next one at t + dt (a timer, not
        a task that sleeps: one wake-up of the loop per step instead of two)."""
        t = loop.time() if t is None else t
        try:
            self._step()
        except Exception:  # pragma: no cover - a plant bug must not kill the stand-in silently
            log.exception("sim vehicle step failed")
        self._timer = loop.call_at(t + self.dt, self._run, loop, t + self.dt)
