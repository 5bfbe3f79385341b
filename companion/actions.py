"""What the daemon does to the vehicle: a transition's actions, and the watchdog that stands in for a stalled loop."""

from __future__ import annotations

import asyncio
import logging
import math
import sys
import threading
import time
import traceback

from . import statemachine as S
from .safety import Watchdog as StallTimer
from .vehicle.base import Vehicle, VehicleError

log = logging.getLogger("companion")

ACTION_WAIT_MAX = 3.0  # s a transition's actions wait for the previous one's (a MAVLink command ACKs in < 1 s)
_MODE_ACTIONS = (S.Action.AUTOPILOT_TAKEOFF, S.Action.START_OFFBOARD, S.Action.AUTOPILOT_HOLD,
                 S.Action.AUTOPILOT_LAND)


async def carry_out(tr: S.Transition, vehicle: Vehicle, sm: S.FlightStateMachine, *, altitude: float,
                    offboard_retries: int, clock, post, event) -> None:
    """Carry out a transition's actions on the vehicle in order. A refusal stops there and becomes an
    event: ``event(kind, detail)`` for the record, ``post(sm_event, detail)`` for the state machine
    (OffboardRefused, or an Error unless the transition already lands or kills)."""
    for action in tr.actions:
        try:
            if action == S.Action.ARM:
                await vehicle.arm()
            elif action == S.Action.AUTOPILOT_TAKEOFF:
                await vehicle.takeoff(altitude)
            elif action == S.Action.START_OFFBOARD:
                await start_offboard(vehicle, offboard_retries)
            elif action == S.Action.AUTOPILOT_HOLD:
                await vehicle.hold()
            elif action == S.Action.AUTOPILOT_LAND:
                await vehicle.land()
            elif action == S.Action.STOP_OFFBOARD:
                # stop streaming only (the driver switches no mode: that would fight a pilot)
                await vehicle.stop_offboard()
            elif action == S.Action.KILL:
                await vehicle.kill()
            if action in _MODE_ACTIONS:
                # the takeover check counts from when the vehicle accepted the mode, not when we asked
                sm.command_accepted(clock())
        except VehicleError as exc:
            event("vehicle_refused", f"{action.name}: {exc}")
            if action == S.Action.START_OFFBOARD:
                post(S.OffboardRefused(str(exc)), str(exc))
            elif tr.target not in (S.Phase.FAILSAFE_LAND, S.Phase.KILLED):
                post(S.Error(f"{action.name} refused: {exc}"), str(exc))
            return


async def after(previous: asyncio.Future | None, work) -> None:
    """Run ``work`` once ``previous`` (an earlier transition's actions) has finished, however it ended.

    Transitions' actions reach the vehicle in the order of the transitions. An offboard start still on its
    way (FORMATION's, acknowledged late on a loaded link) when the loop stalls and the daemon holds must not
    be acknowledged after the Hold: the vehicle would fly on in OFFBOARD while the daemon holds, and the
    takeover check would call that a pilot. A transition with KILL does not wait. After ACTION_WAIT_MAX the
    next actions go ahead anyway (each MAVSDK command has its own timeout too)."""
    try:
        if previous is not None and not previous.done():
            done, _ = await asyncio.wait([previous], timeout=ACTION_WAIT_MAX)
            if not done:
                log.warning("the previous transition's actions are still running after %.0f s: going on "
                            "without them", ACTION_WAIT_MAX)
    except asyncio.CancelledError:
        work.close()  # never started
        raise
    await work


async def start_offboard(vehicle: Vehicle, retries: int) -> None:
    """Offboard needs setpoints streamed first: HOVER streams them already (>= 1 s); retry as configured."""
    last = None
    for _ in range(retries + 1):
        try:
            await vehicle.start_offboard()
            return
        except VehicleError as exc:
            last = exc
            await asyncio.sleep(0.2)
    raise VehicleError(f"offboard refused after {retries + 1} attempts: {last}")


class Watchdog(threading.Thread):
    """Sends the vehicle a safe setpoint from its own thread if the loop stops ticking.

    The timing is safety.Watchdog's; this thread only polls it and, while the
    daemon streams, re-sends a zero-velocity setpoint every ``timeout`` of a stall."""

    def __init__(self, vehicle: Vehicle, timeout: float, clock=time.monotonic):
        super().__init__(name="companion-watchdog", daemon=True)
        self.vehicle, self.timeout, self.clock = vehicle, timeout, clock
        self.timer = StallTimer(timeout, start=clock())
        self.armed = False  # only while the daemon streams setpoints
        self.fired = 0
        self.stalls = 0  # stalls (a stall re-sends every timeout but counts once)
        self._loop_thread: int | None = None
        self._stalled = False
        self._stop = threading.Event()

    def kick(self, streaming: bool) -> None:
        self.timer.kick(self.clock())
        self.armed = streaming
        self._loop_thread = threading.get_ident()  # the loop's thread kicks
        self._stalled = False

    def where(self) -> str:
        """The loop thread's innermost frames, innermost first ('' when unknown): what it was doing when
        the watchdog woke. A stall with no CPU (an overloaded machine) shows wherever the thread resumed."""
        frame = sys._current_frames().get(self._loop_thread) if self._loop_thread is not None else None
        if frame is None:
            return ""
        stack = traceback.extract_stack(frame)[-5:]
        return " <- ".join(f"{f.name} ({f.filename.rsplit('/', 2)[-1]}:{f.lineno})" for f in reversed(stack))

    def run(self) -> None:
        # wake when the last kick would be ``timeout`` old, not on a fixed poll: a stall is caught at timeout
        # (not up to 1.5 timeout), and a loop kicking every tick wakes this thread every timeout - T, not
        # every timeout / 2 (each wake-up costs CPU; benchmarks/bench_wakeup.py)
        wait = self.timeout / 2
        while not self._stop.wait(wait):
            now = self.clock()
            if self.armed and self.timer.expired(now):
                stalled = self.timer.age(now)
                try:
                    self.vehicle.safe_setpoint_threadsafe()
                except Exception:  # pragma: no cover - last line of defence
                    log.exception("watchdog could not send the safe setpoint")
                if not self._stalled:
                    self._stalled = True
                    self.stalls += 1
                    log.error("control loop stalled for %.0f ms: zero-velocity setpoint sent (loop in: %s)",
                              stalled * 1e3, self.where() or "unknown")
                self.fired += 1
                self.timer.kick(now)  # re-send every timeout while stalled
            wait = self.next_wait(now)

    def next_wait(self, now: float) -> float:
        """How long to sleep: until the last kick is ``timeout`` old (at least timeout / 20, so an early wake
        never spins); timeout / 2 before the first kick."""
        age = self.timer.age(now)
        if not math.isfinite(age):
            return self.timeout / 2
        return min(self.timeout, max(self.timeout - age, self.timeout / 20))

    def stop(self) -> None:
        self._stop.set()
